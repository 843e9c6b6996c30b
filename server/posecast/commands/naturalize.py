"""``posecast naturalize``: fill in the dependent joints of an animation keyed for a few."""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

#: A joint that moved less than this (degrees, in any frame) is unchanged.
UNCHANGED_DEG = 1e-3


def register(sub: Any) -> None:
    p = sub.add_parser(
        "naturalize",
        help="add dependent joint motion (spine, shoulders) to a BVH keyed for a few joints",
        description="Read a BVH animated for a few joints (arms, hands, head), retarget it "
        "onto the canonical skeleton, apply the PCA scaling filter of the database's "
        "upper-body PCA to every frame (section 4 of Egges & Magnenat-Thalmann 2005) and "
        "write the result on the canonical skeleton. The root and legs are unchanged. "
        "--mode map instead estimates only the dependent joints (spine, neck, clavicles "
        "the input leaves at neutral, or --free) by a MAP projection on the PCA and keeps "
        "every other joint exactly as keyed: on real gestures held out of the PCA it "
        "recovers the dependent joints better (26% below the neutral error against 16% "
        "for the filter) but it estimates absolute postures like the database's, so a "
        "neutral input gets the data's typical shoulder girdle (clavicles ~20 deg).",
    )
    p.add_argument("input", metavar="IN.bvh", help="the keyed animation")
    p.add_argument("-o", "--output", required=True, metavar="OUT.bvh", help="where to write")
    p.add_argument("--database", default=None, help="database file (default: built-in)")
    p.add_argument(
        "--filter-start", type=float, default=None, help="components kept whole (default 20 of 48)"
    )
    p.add_argument(
        "--filter-width",
        type=float,
        default=4.0,
        help="components over which the scale falls to 0 (default 4)",
    )
    p.add_argument("--filter-shape", default="ramp", choices=("step", "ramp", "cosine"))
    p.add_argument(
        "--mode",
        default="scale",
        choices=("scale", "map"),
        help="scale: the paper's filter (default); map: estimate the dependent joints only",
    )
    p.add_argument(
        "--noise",
        type=float,
        default=None,
        help="map mode: noise variance of the keyed joints, rad^2 (default 1e-4)",
    )
    p.add_argument(
        "--free",
        default="",
        metavar="JOINTS",
        help="map mode: the joints to estimate (default: spine, neck and clavicles that "
        "stay at neutral in the input)",
    )
    p.add_argument(
        "--keep",
        default="",
        metavar="JOINTS",
        help="protected joints, unchanged by the filter (e.g. 'l_elbow,l_wrist')",
    )
    p.set_defaults(func=run)


def _fail(msg: str) -> int:
    print(f"posecast naturalize: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from posecast.engine.core import rotations as R
    from posecast.engine.core.skeleton import CANONICAL, LOWER_MASK, UPPER_MASK
    from posecast.engine.database.pca import upper_body_vectors
    from posecast.engine.gesture.pcafilter import (
        DEFAULT_NOISE,
        FilterSpec,
        apply_matrix,
        dependent_mask,
        joint_mask,
        pc_coefficients,
        pc_energy_above,
    )
    from posecast.formats.database import DatabaseError

    from ..formats.bvh import BVHError, read_bvh, write_bvh
    from ..formats.database import open_database
    from ..formats.retarget import RetargetError, retarget

    try:
        noise = DEFAULT_NOISE if args.noise is None else args.noise
        spec = FilterSpec(args.filter_start, args.filter_width, args.filter_shape, args.mode,
                          noise)  # fmt: skip
        keep = joint_mask(args.keep) if args.keep.strip() else None
        free = joint_mask(args.free) if args.free.strip() else None
        if free is not None and args.mode != "map":
            raise ValueError("--free needs --mode map")
        if free is not None and np.any(free & LOWER_MASK):
            raise ValueError("--free takes upper-body joints only (vl5 and above)")
    except ValueError as e:
        return _fail(str(e))
    try:
        db = open_database(args.database)
        motion = read_bvh(args.input)
        rt = retarget(motion)
    except (DatabaseError, BVHError, RetargetError) as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"{args.input}: {e.strerror or e}")
    q = R.quat_fix(np.asarray(rt.rotations, np.float64), axis=0)
    exp = R.expmap_unwrap(R.expmap_from_quat(q), axis=0)
    model = db.pca_upper
    if spec.mode == "map":
        est = dependent_mask(exp, tol=1e-4) if free is None else free
        if keep is not None:
            est = est & ~keep
        if not est.any():
            return _fail(
                "nothing to estimate: the input animates every dependent joint (spine, neck, "
                "clavicles)"
                + (" or --keep protects it" if keep is not None else "")
                + "; name joints to estimate with --free"
            )
        keep = ~est  # every joint not estimated stays exactly as keyed
    else:
        est = None
        if keep is not None and np.all(keep[UPPER_MASK]):
            return _fail("nothing to filter: --keep protects every upper-body joint")
    out = apply_matrix(exp, model, spec.matrix(model, est), keep)
    q_out = R.quat_from_expmap(out)
    q_out[:, LOWER_MASK] = q[:, LOWER_MASK]  # bit-exact root and legs
    if keep is not None:
        q_out[:, keep] = q[:, keep]  # bit-exact protected and held joints
    try:
        write_bvh(args.output, list(CANONICAL.names), CANONICAL.parents, CANONICAL.offsets,
                  CANONICAL.end_offsets, rt.fps, rt.root_pos, q_out)  # fmt: skip
    except OSError as err:
        return _fail(f"{args.output}: {err.strerror or err}")
    k = int(spec.resolved_start(model.dim))
    before = pc_energy_above(pc_coefficients(upper_body_vectors(exp), model), k)
    after = pc_energy_above(pc_coefficients(upper_body_vectors(out), model), k)
    moved = np.degrees(R.quat_angle(q_out, q)).max(axis=0)
    if float(moved.max()) < UNCHANGED_DEG:
        print(f"posecast naturalize: warning: the output is the input: no joint moved by "
              f"{UNCHANGED_DEG:g} deg or more", file=sys.stderr)  # fmt: skip
    top = np.argsort(moved)[::-1][:5]
    how = (
        f"filter from PC {k} of {model.num_components}, {spec.shape}"
        if est is None
        else "MAP estimate of " + " ".join(CANONICAL.names[j] for j in np.flatnonzero(est))
    )
    print(f"naturalized {rt.num_frames} frames ({rt.profile} skeleton, {how}): energy above "
          f"PC {k} median "
          f"{np.median(before):.4f} -> {np.median(after):.4f}; most changed joints: "
          + ", ".join(f"{CANONICAL.names[j]} {moved[j]:.1f} deg" for j in top),
          file=sys.stderr)  # fmt: skip
    return 0
