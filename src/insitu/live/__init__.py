"""Live capture: frames streamed from a device fused as they arrive into a volume whose
mesh, objects and search are available while scanning, and which becomes a normal version
when the session closes."""
