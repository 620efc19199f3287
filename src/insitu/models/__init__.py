"""Vision-language encoders, segmenters and vocabularies, behind one protocol.

Heavy backends (OpenCLIP, the bridge's networks) are imported only when an encoder is built,
and each name here loads with its submodule on first use (the names: ``__init__.pyi``): a
search reads the registry and the bridge's text side, never torch.
"""

import lazy_loader

__getattr__, __dir__, __all__ = lazy_loader.attach_stub(__name__, __file__)
