"""`soma infer`: a trained model + a BVH motion -> a predictions store (paper section 4.1).

The stage is `soma_cli.pipeline.infer`; this module declares the options.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from soma_cli.commands.options import (bind_option, bvh_units_option, device_option, force_option, joint_map_option,
                                       motion_option, motion_up_option, out_option, resume_option, retarget_option,
                                       skeleton_tolerance_option, threads_option)
from soma_cli.pipeline.infer import DEFAULT_BATCH, DEFAULT_THREADS


def infer(
    model_dir: Optional[Path] = typer.Argument(
        None, metavar="MODEL", show_default=False,
        help="A model folder (soma train). Omitted: the last model manifest line on stdin."),
    motion: Path = motion_option(
        "The motion to deform the body with, on the bind skeleton (or any with "
        "--retarget).", required=True),
    bvh_units: str = bvh_units_option('the motion BVH'),
    bind: Optional[Path] = bind_option('The canonical store the model was trained on. Default: the one soma train recorded in the model.'),
    out: Optional[Path] = out_option('OUT.zarr', "The predictions store to write. Default: the motion's name with .predictions.zarr beside it."),
    muscles: bool = typer.Option(False, "--individual-muscles",
                                 help="Also move the individual muscles of the template by their binding."),
    muscle: Optional[str] = typer.Option(
        None, "--only-muscle", metavar="NAME", show_default=False,
        help="Only this individual muscle (implies --individual-muscles)."),
    retarget: bool = retarget_option(),
    joint_map: Optional[Path] = joint_map_option(),
    motion_up: str = motion_up_option("the subject's is y, as soma synth's"),
    skeleton_tolerance: float = skeleton_tolerance_option("Without --retarget: largest difference (metres) allowed between a joint OFFSET of the motion and the bind skeleton's."),
    batch_size: int = typer.Option(
        DEFAULT_BATCH, "--batch-size", metavar="N", min=1,
        help="Frames per batch (memory: about 10 x N x vertices x 12 bytes; a batch is computed while the one "
             "before is written)."),
    threads: int = threads_option(
        DEFAULT_THREADS, "CPU threads of torch (more pay off only on an idle many-core machine); one more thread writes the "
        "store."),
    device: str = device_option('Where to run: auto = cuda when a GPU is available.'),
    force: bool = force_option('Replace the output if it exists.'),
    resume: bool = resume_option(),
) -> None:
    """Deform the subject's layers with a motion: per frame D_musc, D_res = model(r*), then
    skin = LBS(S_bind + D_musc + D_res), muscle = LBS(M_bind + D_musc), bone = LBS(B_bind) (paper 4.1).

    With --individual-muscles each individual-muscle vertex u, bound to a muscle-layer triangle with barycentric
    coordinates b, moves by the supplementary's transfer equation u~ = u + sum_j b_j D_musc(v_j) and is
    skinned with the triangle's interpolated weights; --only-muscle NAME keeps one muscle. The motion's skeleton
    must be the bind skeleton (names, parents, OFFSETs within --skeleton-tolerance), or any with --retarget
    (as soma export --retarget: joints by name or --joint-map, the root scaled by leg length; the store's
    attribute "retarget" records the mapping), and the template must be
    the one the model was trained on (its digest is in the model). The store holds d_musc, d_res, skin,
    muscle, bone (T, N, 3), faces, and with --individual-muscles muscles (T, Nm, 3), muscle_faces, muscle_vertex_offsets
    and attribute muscle_names. Prints one manifest line (kind "predictions") with frames and vertices. A
    run interrupted with --resume is continued by the same command with --resume: the batches written are
    not predicted again.
    """
    from soma_cli.formats.manifest import emit, input_path
    from soma_cli.pipeline import infer as stage

    emit(**stage.infer(input_path(model_dir, "model", "model folder"), motion, out, bind=bind, muscles=muscles,
                       muscle=muscle, bvh_units=bvh_units, retarget=retarget, joint_map=joint_map,
                       motion_up=motion_up, skeleton_tolerance=skeleton_tolerance,
                       batch_size=batch_size, threads=threads, device=device, force=force, resume=resume))
