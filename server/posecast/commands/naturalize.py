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
        "onto the canonical skeleton (a file already on it is taken exactly as it is), "
        "estimate the dependent joints (spine, neck, clavicles) and write the result on "
        "the canonical skeleton. The default, --mode regress, estimates the dependent "
        "joints the input leaves at neutral (or --free) from the arms and head with a "
        "model fitted on the database's gestures and keeps every other joint exactly as "
        "given (on held-out lexemes of ../shared/mocap with the recording's family and "
        "style 21-56% below the error of leaving them at neutral: `posecast evaluate "
        "naturalize`). --mode scale is the paper's "
        "PC-scaling filter (section 4 of Egges & Magnenat-Thalmann 2005: every upper-body "
        "joint changes, the keyed ones too); --mode map the Gaussian conditional mean "
        "under the upper-body PCA. The root and legs are never changed.",
    )
    p.add_argument("input", metavar="IN.bvh", help="the keyed animation")
    p.add_argument("-o", "--output", required=True, metavar="OUT.bvh", help="where to write")
    p.add_argument("--database", default=None, help="database file (default: built-in)")
    p.add_argument(
        "--mode",
        default="regress",
        choices=("regress", "scale", "map"),
        help="regress: the learned dependent-joint model (default); scale: the paper's "
        "filter; map: the PCA conditional mean",
    )
    p.add_argument(
        "--family",
        default=None,
        metavar="NAME",
        help="regress mode: the input was retargeted from this skeleton family of the "
        "database (e.g. bandai-namco): estimate relative to its rest posture (default: "
        "the canonical neutral posture, for motion keyed on our skeleton)",
    )
    p.add_argument(
        "--style",
        default=None,
        metavar="NAME",
        help="regress mode, with --family: the input comes from the capture session of "
        "the database's gestures of this style (e.g. normal): estimate relative to that "
        "session's rest posture, with the weights fitted that way",
    )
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
        "--noise",
        type=float,
        default=None,
        help="map mode: noise variance of the keyed joints, rad^2 (default 1e-4)",
    )
    p.add_argument(
        "--free",
        default="",
        metavar="JOINTS",
        help="regress and map modes: the joints to estimate (default: spine, neck and "
        "clavicles that stay at neutral in the input)",
    )
    p.add_argument(
        "--keep",
        default="",
        metavar="JOINTS",
        help="protected joints, returned exactly as given (e.g. 'l_elbow,l_wrist')",
    )
    p.set_defaults(func=run)


def _fail(msg: str) -> int:
    print(f"posecast naturalize: error: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from posecast.engine.core import rotations as R
    from posecast.engine.core.skeleton import CANONICAL, LOWER_MASK, UPPER_MASK
    from posecast.engine.database.pca import upper_body_vectors
    from posecast.engine.gesture.dependent import (
        DEPENDENT_JOINTS,
        dependent_model,
        fit_dependent_model,
    )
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
        if free is not None and args.mode == "scale":
            raise ValueError("--free needs --mode regress or map")
        if free is not None and np.any(free & LOWER_MASK):
            raise ValueError("--free takes upper-body joints only (vl5 and above)")
        if free is not None and args.mode == "regress" and np.any(free & ~joint_mask(
                DEPENDENT_JOINTS)):  # fmt: skip
            raise ValueError(f"--mode regress estimates {', '.join(DEPENDENT_JOINTS)} only")
        if args.family is not None and args.mode != "regress":
            raise ValueError("--family needs --mode regress")
        if args.style is not None and args.family is None:
            raise ValueError("--style needs --family")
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
    if spec.mode in ("map", "regress"):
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
    if spec.mode == "regress":
        dep = fit_dependent_model(db) if args.style is not None else dependent_model(db)
        if args.family is not None and args.family not in dep.rests:
            known = ", ".join(sorted(dep.rests)) or "none"
            return _fail(f"--family {args.family!r} is not a family of the database "
                         f"(families with rest postures: {known})")  # fmt: skip
        if args.style is not None and not dep.has_session(args.family, args.style):
            known = ", ".join(sorted(k.split(":", 1)[1] for k in dep.session_rests
                                     if k.split(":", 1)[0] == args.family)) or "none"  # fmt: skip
            return _fail(f"--style {args.style!r}: the database has no rest posture of "
                         f"{args.family} in that style (styles: {known})")  # fmt: skip
        out = dep.apply(exp, est, args.family, args.style)
    else:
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
    moved = np.degrees(R.quat_angle(q_out, q)).max(axis=0)
    if float(moved.max()) < UNCHANGED_DEG:
        print(f"posecast naturalize: warning: the output is the input: no joint moved by "
              f"{UNCHANGED_DEG:g} deg or more", file=sys.stderr)  # fmt: skip
    top = np.argsort(moved)[::-1][:5]
    changed = ", ".join(f"{CANONICAL.names[j]} {moved[j]:.1f} deg" for j in top)
    skel = "canonical skeleton, taken as is" if rt.exact else f"{rt.profile} skeleton"
    if spec.mode == "scale":
        k = int(spec.resolved_start(model.dim))
        before = pc_energy_above(pc_coefficients(upper_body_vectors(exp), model), k)
        after = pc_energy_above(pc_coefficients(upper_body_vectors(out), model), k)
        how = (f"filter from PC {k} of {model.num_components}, {spec.shape}: energy above "
               f"PC {k} median {np.median(before):.4f} -> {np.median(after):.4f}")  # fmt: skip
    else:
        assert est is not None
        names = " ".join(CANONICAL.names[j] for j in np.flatnonzero(est))
        what = "learned estimate" if spec.mode == "regress" else "MAP estimate"
        rest = f", rest posture of {args.family}" if args.family else ""
        rest += f" in style {args.style}" if args.style else ""
        how = f"{what} of {names}{rest}"
    print(f"naturalized {rt.num_frames} frames ({skel}, {how}); most changed joints: "
          f"{changed}", file=sys.stderr)  # fmt: skip
    return 0
