"""``scanner patterns --out DIR [--projector WxH]``: write the pattern set as PNGs + sequence.json."""

from __future__ import annotations

import argparse
import json

from scanner.errors import ParameterError
from scanner.patterns import PatternSet, write_pattern_set


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise ParameterError(f"size {text!r} is not WIDTHxHEIGHT") from exc
    return w, h


def add_pattern_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--projector", default="1280x800", help="projector size WxH in pixels")
    p.add_argument("--period", type=float, default=None, help="fringe period in projector pixels")
    p.add_argument("--steps", type=int, default=None, help="phase steps N (>= 3)")
    p.add_argument("--gray-bits", type=int, default=None, help="Gray-code bits (default: cover width)")
    p.add_argument("--no-complementary", action="store_true", help="omit the complementary Gray bit")
    p.add_argument("--inverse", action="store_true", help="add an inverted frame per Gray frame")
    p.add_argument("--no-white-black", action="store_true", help="omit the all-on/all-off frames")
    p.add_argument("--fringe", choices=("binary", "sine"), default="binary")


def pattern_set_from_args(args: argparse.Namespace) -> PatternSet:
    w, h = parse_size(args.projector)
    kw: dict = {"width": w, "height": h, "complementary": not args.no_complementary,
                "inverse": args.inverse, "white_black": not args.no_white_black,
                "fringe": args.fringe, "gray_bits": args.gray_bits}
    if args.period is not None:
        kw["period_px"] = args.period
    if args.steps is not None:
        kw["steps"] = args.steps
    return PatternSet(**kw)


def run(args: argparse.Namespace) -> int:
    seq = write_pattern_set(args.out, pattern_set_from_args(args))
    if args.json:
        print(json.dumps({"ok": True, "out": str(args.out), "frames": len(seq), "coding": seq.coding}))
    else:
        print(f"wrote {len(seq)} frames and sequence.json to {args.out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("patterns", help="write the projected pattern set (PNGs + sequence.json)")
    p.add_argument("--out", required=True, help="output folder")
    add_pattern_options(p)
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)
