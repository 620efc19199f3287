"""Launcher of a live server for tests and the load benchmark: the app with the test-only
oracle encoder (made from the given synthetic captures), run by uvicorn on 127.0.0.1.

    python tests/server/live_server.py --data DIR --captures A,B --vocabulary F \\
        (--fd N | --port P) [--encode-delay S] [--slow-actions S]

``--fd`` serves on an already bound socket inherited from the parent (no port race).
``--encode-delay`` spends that long before each frame is encoded (a job long enough to kill or
cancel; ``--busy``: computing on the CPU, like a real encoder, instead of asleep);
``--slow-actions`` sleeps before storing an action whose name starts with ``slow-`` (a user
action long enough to kill in the middle).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import uvicorn
from server_helpers import TOKEN, SlowEncoder

from insitu.server import ServerSettings, create_app
from insitu.store import Store
from insitu.synth.oracle import OracleEncoder


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--data", required=True)
    p.add_argument("--captures", required=True, help="comma-separated synthetic captures")
    p.add_argument("--vocabulary", required=True)
    p.add_argument("--fd", type=int)
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--voxel", type=float, default=0.08)
    p.add_argument("--dim", type=int, default=16, help="feature width of the oracle")
    p.add_argument("--encode-delay", type=float, default=0.0)
    p.add_argument("--busy", action="store_true", help="spend the delay computing, not asleep")
    p.add_argument("--slow-actions", type=float, default=0.0)
    args = p.parse_args()

    oracle = OracleEncoder(args.captures.split(","), dim=args.dim)
    encoder = (
        SlowEncoder(oracle, args.encode_delay, busy=args.busy) if args.encode_delay else oracle
    )
    if args.slow_actions:
        original = Store.add_label

        def slow_add_label(self, space, version, action, payload):
            if str(payload.get("name") or "").startswith("slow-"):
                time.sleep(args.slow_actions)
            return original(self, space, version, action, payload)

        Store.add_label = slow_add_label
    settings = ServerSettings(
        data=args.data,
        token=TOKEN,
        encoder=OracleEncoder.name,
        vocabulary_file=args.vocabulary,
        voxel_size_m=args.voxel,
        sse_interval_s=0.05,
    )
    app = create_app(settings, encoder_factory=lambda _spec: encoder)
    config = {"fd": args.fd} if args.fd is not None else {"host": "127.0.0.1", "port": args.port}
    uvicorn.run(app, log_level="warning", **config)


if __name__ == "__main__":
    main()
