"""``posecast convert``: retarget BVH files onto the canonical skeleton and write BVH.

One input and ``-o x.bvh`` writes that file; several inputs, or ``-o`` naming a folder
(an existing one, or a path ending in ``/``), write ``<folder>/<input stem>.bvh`` each.
The output is the canonical 25-joint H-Anim skeleton in metres, root with 6 channels,
so anyone can compare our view of a clip with the source in a BVH viewer. Which source
joint is which canonical one comes from the names where the skeleton's structure agrees,
else from the structure (``formats.bonemap``); ``--save-bone-map`` writes the mapping
used, ``--bone-map`` imposes one. A file already
on the canonical skeleton (our own output) is copied exactly: converting it is the
identity.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from posecast.engine.core.rotations import EULER_ORDERS
from posecast.engine.core.skeleton import CANONICAL, PROFILES, REST_ROOT_HEIGHT


def register(sub: Any) -> None:
    p = sub.add_parser(
        "convert",
        help="retarget BVH files onto the canonical skeleton, write BVH",
        description="Retarget BVH files onto posecast's canonical H-Anim skeleton and write "
        "them as BVH (metres): one input and -o FILE.bvh, or any inputs and -o FOLDER/.",
    )
    p.add_argument("inputs", nargs="+", metavar="IN.bvh", help="source BVH files")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output file or folder")
    p.add_argument(
        "--order",
        default="ZXY",
        type=str.upper,
        choices=EULER_ORDERS,
        help="Euler order of the written rotation channels (default ZXY)",
    )
    p.add_argument(
        "--units",
        default="auto",
        help="source length unit: auto, m, cm, mm, inch, cmu, or metres per unit",
    )
    p.add_argument(
        "--reference",
        default=None,
        metavar="FILE[:FRAME]",
        help="clip (same skeleton) whose frame (default 0) is the standing reference for "
        "every input, e.g. ACCAD's Female1_A01_Stand.bvh for clips that start crouching",
    )
    p.add_argument(
        "--profile",
        default=None,
        choices=[*sorted(PROFILES), "structure"],
        help="joint-name profile of the sources, or 'structure' (the skeleton's chains and "
        "geometry decide); default: the detected profile where the structure agrees with "
        "it, else the structure",
    )
    p.add_argument(
        "--bone-map",
        default=None,
        metavar="MAP.toml",
        help="which source joint is which canonical joint (a [joints] table of "
        '"source" = "canonical", as --save-bone-map writes it): used instead of names',
    )
    p.add_argument(
        "--save-bone-map",
        default=None,
        metavar="MAP.toml",
        help="write the mapping used for the (first) input, to check or edit and pass back "
        "with --bone-map",
    )
    p.set_defaults(func=run)


def _fail(msg: str) -> int:
    print(f"posecast convert: error: {msg}", file=sys.stderr)
    return 1


def _units(text: str) -> str | float:
    try:
        return float(text)
    except ValueError:
        return text


def plan_outputs(inputs: list[Path], output: str) -> list[Path]:
    """Output path of each input; ValueError (with the reason) if they clash."""
    out = Path(output)
    to_dir = len(inputs) > 1 or output.endswith(("/", "\\")) or out.is_dir()
    if not to_dir:
        if out.suffix.lower() != ".bvh":
            raise ValueError(f"output file {output!r} must end in .bvh (or name a folder/)")
        targets = [out]
    else:
        if out.exists() and not out.is_dir():
            raise ValueError(f"{output!r} is a file; several inputs need a folder")
        targets = [out / (p.stem + ".bvh") for p in inputs]
        seen: dict[Path, Path] = {}
        for src, dst in zip(inputs, targets, strict=True):
            if dst in seen:
                raise ValueError(f"{seen[dst]} and {src} would both write {dst}")
            seen[dst] = src
    for src, dst in zip(inputs, targets, strict=True):
        if src.resolve() == dst.resolve():
            raise ValueError(f"output {dst} would overwrite its input")
    return targets


def run(args: argparse.Namespace) -> int:
    from ..formats.bonemap import BoneMapError, load_bone_map, save_bone_map
    from ..formats.bvh import UNIT_FACTORS, BVHError, read_bvh, write_bvh
    from ..formats.retarget import RetargetError, retarget

    inputs = [Path(p) for p in args.inputs]
    try:
        targets = plan_outputs(inputs, args.output)
        units = _units(args.units)
        if isinstance(units, float) and not (units > 0 and np.isfinite(units)):
            raise ValueError(f"--units must be a positive number of metres, got {args.units}")
        if isinstance(units, str) and units.lower() not in ("auto", *UNIT_FACTORS):
            raise ValueError(
                f"--units must be auto, {', '.join(UNIT_FACTORS)} or a number, got {units!r}"
            )
    except ValueError as exc:
        return _fail(str(exc))
    bone_map = None
    if args.bone_map is not None:
        if args.profile is not None:
            return _fail("give --bone-map or --profile, not both")
        try:
            bone_map = load_bone_map(args.bone_map)
        except BoneMapError as exc:
            return _fail(f"--bone-map: {exc}")
    reference = None
    if args.reference is not None:
        path, _, frame = args.reference.rpartition(":")
        if not path or not frame.isdigit():
            path, frame = args.reference, "0"
        try:
            reference = (read_bvh(Path(path), units=units), int(frame))
        except BVHError as exc:
            return _fail(f"--reference: {exc}")
        except OSError as exc:
            return _fail(f"--reference: {exc.filename or path}: {exc.strerror or exc}")
    offsets = np.array(CANONICAL.offsets)
    offsets[0] = (0.0, REST_ROOT_HEIGHT, 0.0)  # so the rest pose stands on the floor
    for src, dst in zip(inputs, targets, strict=True):
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                motion = read_bvh(src, units=units)
            for w in caught:
                print(f"posecast convert: warning: {w.message}", file=sys.stderr)
            result = retarget(motion, reference=reference, profile=args.profile,
                              bone_map=bone_map)  # fmt: skip
            dst.parent.mkdir(parents=True, exist_ok=True)
            write_bvh(
                dst,
                list(CANONICAL.names),
                CANONICAL.parents,
                offsets,
                CANONICAL.end_offsets,
                result.fps,
                result.root_pos,
                result.rotations,
                order=args.order,
            )
        except (BVHError, RetargetError) as exc:
            return _fail(str(exc))
        except OSError as exc:
            return _fail(f"{exc.filename or src}: {exc.strerror or exc}")
        if result.exact:
            how = "already on the canonical skeleton: copied exactly"
        elif result.profile in ("structure", "bone-map"):
            how = f"mapped by the {result.profile}, {len(result.mapping)} joints"
        else:
            how = f"profile {result.profile}, {len(result.mapping)} joints mapped"
        if result.note:
            how += f" ({result.note})"
        if args.save_bone_map is not None and src == inputs[0]:
            try:
                save_bone_map(args.save_bone_map, result.mapping, str(src), result.profile)
            except OSError as exc:
                return _fail(f"--save-bone-map: {exc.filename or args.save_bone_map}: "
                             f"{exc.strerror or exc}")  # fmt: skip
        print(
            f"{src} -> {dst}: {result.num_frames} frames at {result.fps:g} fps, {how}, "
            f"units x{motion.scale:g}, scale {result.scale:.3f}"
        )
    return 0
