"""Scan a region of the slide on a remote RetroScope, from any computer on the lab network.

    python examples/remote_scan.py --url http://raspberrypi.local:8000 --token TOKEN --rows 3 --cols 3 \
        --center-um 1500 -800 --out scan-preview.jpg

It takes the control lease, moves to the region's centre, focuses there (autofocus job), runs the tile-scan
job over the region with a progress line, then takes a snapshot of the centre and saves it. All the work runs
on the instrument as jobs; this script only calls the API (retroscope.client).
"""

from __future__ import annotations

import argparse
import sys

from retroscope.client import JobFailed, Microscope, MicroscopeError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=None, help="the server token (needed beyond loopback)")
    ap.add_argument("--rows", type=int, default=3)
    ap.add_argument("--cols", type=int, default=3)
    ap.add_argument("--overlap-pct", type=float, default=15.0)
    ap.add_argument("--center-um", type=float, nargs=2, default=None, metavar=("X", "Y"),
                    help="stage position of the region's centre (default: where the stage is)")
    ap.add_argument("--autofocus", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--out", default=None, help="save a snapshot of the centre here (PNG/JPEG)")
    args = ap.parse_args(argv)

    def bar(fraction: float, message: str) -> None:
        print(f"\r  [{'#' * int(30 * fraction):30s}] {fraction:5.0%} {message[:40]:40s}", end="", flush=True)

    with Microscope(args.url, args.token, client_id="remote-scan") as scope:
        try:
            scope.take_lease("examples/remote_scan.py")
            if args.center_um is not None:
                scope.move_to(x_um=args.center_um[0], y_um=args.center_um[1])
            pos = scope.position()
            print(f"region centre: x {pos['x_um']:.1f} µm, y {pos['y_um']:.1f} µm")
            if args.autofocus:
                print("autofocus")
                af = scope.run("autofocus", progress=bar)
                print(f"\n  focus at z {af['z_um']:.2f} µm (confidence {af['confidence']:.2f})")
            print(f"scan {args.rows}×{args.cols}, overlap {args.overlap_pct:g} %")
            plan = {"kind": "grid", "rows": args.rows, "cols": args.cols, "overlap_pct": args.overlap_pct,
                    "center_um": [pos["x_um"], pos["y_um"]]}
            res = scope.run("scan", {"plan": plan, "focus": {"mode": "none"}}, progress=bar)
            print(f"\n  {res['tiles']} tiles in {res['scan_s']:.1f} s, on the instrument in {res['out']}")
            if args.out:
                import cv2

                scope.move_to(x_um=pos["x_um"], y_um=pos["y_um"])
                img = scope.snapshot()
                cv2.imwrite(args.out, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
                print(f"snapshot of the centre: {args.out} ({img.shape[1]}×{img.shape[0]})")
        except JobFailed as exc:
            print(f"\n{exc}", file=sys.stderr)
            return 1
        except MicroscopeError as exc:
            print(f"\nerror: {exc}", file=sys.stderr)
            return 2
        finally:
            try:
                scope.release_lease()
            except MicroscopeError:
                pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
