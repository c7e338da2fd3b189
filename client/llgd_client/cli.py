"""``llgd-client``: ask the LLGD service for grasps from a shell.

    llgd-client grasp IMAGE PROMPT [--url URL] [--api-key KEY] [--steps N] [--num-grasps K]
                                   [--seed S] [--sampler NAME] [--out annotated.png] [--json]
    llgd-client health [--url URL] [--api-key KEY]

``--url`` defaults to ``LLGD_URL``, else http://localhost:8000; the key to ``LLGD_API_KEY``.
Exit codes: 0 done, 1 the server refused (4xx/5xx, or not ready), 2 usage (bad arguments,
an image file that is not there, ``--out`` without the draw extra), 3 no connection (or no
answer within the timeout). Errors go to stderr, one line each.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import NoReturn, Sequence

from ._client import DEFAULT_TIMEOUT_S, DEFAULT_URL, GraspClient
from ._errors import APIError, ConnectionFailed, LLGDError, RequestTimeout
from ._images import DRAW_EXTRA_HINT
from ._results import GraspResult

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_CONNECTION = 0, 1, 2, 3
PROG = "llgd-client"


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error said in one line (the usage itself is in --help)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{PROG}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    common = _Parser(add_help=False)
    common.add_argument("--url", default=os.environ.get("LLGD_URL", DEFAULT_URL),
                        help="the service (default: $LLGD_URL, else %(default)s)")
    common.add_argument("--api-key", default=os.environ.get("LLGD_API_KEY"),
                        help="bearer key when the service needs one (default: $LLGD_API_KEY)")
    common.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds (default %(default)s)")
    parser = _Parser(prog=PROG, description="Grasp rectangles from the LLGD service.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="{grasp,health}")
    g = sub.add_parser("grasp", parents=[common], help="grasps for what PROMPT names in IMAGE")
    g.add_argument("image", type=Path, help="an image file (JPEG, PNG, WebP, BMP)")
    g.add_argument("prompt", help='what to grasp, e.g. "grasp the red mug by its handle"')
    g.add_argument("--steps", type=int, help="network calls (consistency 1-20, default 3; ode 1-1000)")
    g.add_argument("--num-grasps", type=int, default=1, help="how many grasps, best first (default 1)")
    g.add_argument("--seed", type=int, help="noise seed, for a reproducible answer")
    g.add_argument("--sampler", choices=["consistency", "ode"], help="default consistency")
    g.add_argument("--out", type=Path, help="write the image with the grasps drawn on it (needs the draw extra)")
    g.add_argument("--json", action="store_true", help="print the server's JSON instead of a table")
    sub.add_parser("health", parents=[common], help="is the service alive and ready?")
    return parser


def _table(r: GraspResult) -> str:
    name, version = r.model
    head = (f"found: {'yes' if r.found else 'no'} (presence {r.presence:.3f})  image {r.image_size[0]}x{r.image_size[1]}"
            f"  {r.sampler} {r.steps} steps  seed {r.seed}  model {name} {version}")
    lines = [head]
    if r.grasps:
        lines.append(f"{'rank':>4} {'x':>8} {'y':>8} {'width':>8} {'height':>8} {'angle':>7} {'score':>6}")
        for i, g in enumerate(r.grasps, 1):
            lines.append(f"{i:>4} {g.x:>8.1f} {g.y:>8.1f} {g.width:>8.1f} {g.height:>8.1f} {g.angle:>7.1f} {g.score:>6.2f}")
    lines.append("timing_ms: " + "  ".join(f"{k} {v:.1f}" for k, v in r.timing_ms.items()))
    if r.truncated:
        lines.append("note: the prompt was longer than the model reads and was cut")
    return "\n".join(lines)


def _grasp(client: GraspClient, args: argparse.Namespace) -> int:
    if args.out is not None:
        try:
            import cv2  # noqa: F401  (fail before asking the server, not after)
        except ImportError:
            return _fail(f"--out needs numpy and OpenCV: {DRAW_EXTRA_HINT}", EXIT_USAGE)
    if not args.image.is_file():
        return _fail(f"no image file at {str(args.image)!r}", EXIT_USAGE)
    result = client.grasp(args.image, args.prompt, steps=args.steps, num_grasps=args.num_grasps, seed=args.seed,
                          sampler=args.sampler)
    print(json.dumps(result.raw, indent=2) if args.json else _table(result))
    if args.out is not None:
        import cv2

        from ._drawing import draw

        picture = draw(args.image, result)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR)):
            return _fail(f"could not write {str(args.out)!r} (use a .png or .jpg name in a writable folder)", EXIT_USAGE)
        if not args.json:
            print(f"wrote {args.out}")
    return EXIT_OK


def _health(client: GraspClient) -> int:
    client.health()
    if not client.ready():
        print("alive, not ready (the model is loading or warming up, or the service is shutting down)")
        return EXIT_REFUSED
    print("alive and ready")
    return EXIT_OK


def _fail(message: str, code: int) -> int:
    print(f"{PROG}: error: {' '.join(message.split())}", file=sys.stderr)  # one line, always
    return code


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)  # exits 2 on a usage error
    try:
        with GraspClient(args.url, api_key=args.api_key, timeout=args.timeout) as client:
            return _grasp(client, args) if args.command == "grasp" else _health(client)
    except APIError as exc:
        return _fail(str(exc), EXIT_REFUSED)
    except (ConnectionFailed, RequestTimeout) as exc:
        return _fail(exc.message, EXIT_NO_CONNECTION)
    except LLGDError as exc:
        return _fail(str(exc), EXIT_REFUSED)
    except (ValueError, TypeError, OSError) as exc:  # bad arguments caught by the SDK, an unreadable file
        return _fail(f"{type(exc).__name__}: {exc}", EXIT_USAGE)


if __name__ == "__main__":
    sys.exit(main())
