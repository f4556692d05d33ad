"""Options shared by the commands that run their work in parallel (detect, triangulate, filter, residuals, eval).

One definition, so that `--workers` and `--scheduler` are spelled, defaulted and documented alike everywhere:
each call returns a fresh typer option whose help names the command's unit of work (`tasks`) and what a
cluster's workers must see at the same paths (`paths`). How the tasks run is soma_cli.runtime.parallel.
"""

from __future__ import annotations

import typer

from soma_cli.runtime.parallel import DEFAULT_WORKERS_RULE, SCHEDULER_ENV


def workers_option(tasks: str = "tasks", default: str | None = None, scheduler: bool = True):
    """`--workers N` / `-j N`: local worker processes (None: DEFAULT_WORKERS_RULE, or as `default` says)."""
    default = default or DEFAULT_WORKERS_RULE.replace('tasks', tasks)
    return typer.Option(
        None, "--workers", "-j", metavar="N", min=1, show_default=False,
        help=f"Local worker processes, each working on one of the {tasks} at a time. Default: {default}. 1 runs "
             "in this process, OpenCV on one thread (N workers: N cores)." + (" Ignored with --scheduler."
                                                                                if scheduler else ""))


def scheduler_option(tasks: str = "tasks", paths: str = "the inputs"):
    """`--scheduler ADDRESS` (environment: DASK_SCHEDULER_ADDRESS): run the tasks on a Dask cluster."""
    return typer.Option(
        None, "--scheduler", metavar="ADDRESS", envvar=SCHEDULER_ENV, show_default=False,
        help=f"Run the {tasks} on the Dask cluster of this scheduler (tcp://HOST:PORT) instead of local "
             f"processes; its workers need soma installed (the same version) and {paths} at the same paths.")


# The options below are declared once and used by every command that has them, so that a name, its short form,
# its metavar and its default are the same everywhere; each call takes the words that differ (what is written,
# what the value is for).

def out_option(metavar: str, help: str, required: bool = False):
    """`-o/--out PATH`: what the command writes (`help` says what and its default name)."""
    return typer.Option(... if required else None, "--out", "-o", metavar=metavar, show_default=False, help=help)


def force_option(help: str = "Replace the output if it exists."):
    """`--force`: replace what the command would otherwise refuse to overwrite."""
    return typer.Option(False, "--force", help=help)


def bind_option(help: str):
    """`--bind CANONICAL.zarr`: the canonical store (soma bind); `help` says where it defaults from."""
    return typer.Option(None, "--bind", metavar="CANONICAL.zarr", show_default=False, help=help)


def device_option(help: str = "Where to run: auto = cuda when a GPU is available, else cpu."):
    """`--device auto|cpu|cuda`."""
    from soma_cli.runtime.devices import DEFAULT_DEVICE

    return typer.Option(DEFAULT_DEVICE, "--device", metavar="auto|cpu|cuda", help=help)


def bvh_units_option(what: str = "the motion BVH"):
    """`--bvh-units UNIT|auto`: the length unit of a BVH file (BVH has none); pipeline.motion.metres_per_unit."""
    from soma_cli.formats.bvh import AUTO_BVH_UNITS

    return typer.Option(
        AUTO_BVH_UNITS, "--bvh-units", metavar="UNIT",
        help=f"What one unit of {what} is: mm, cm, dm, m, in, metres per unit, or auto: " + (
            "the unit in which its bind joints lie within the skin (metres first for a subject folder's); the "
            "choice is printed." if what == "the skeleton BVH" else
            "the unit under which its skeleton is the bind skeleton (for another skeleton, with --retarget: "
            "the unit that gives it the bind skeleton's size); the choice is printed."))


def skeleton_tolerance_option(help: str = "Largest difference (metres) allowed between a joint OFFSET of the "
                                          "motion and the bind skeleton's."):
    """`--skeleton-tolerance M`: how far a motion's skeleton may differ from the bind skeleton."""
    from soma_cli.pipeline.motion import DEFAULT_SKELETON_TOLERANCE_M

    return typer.Option(DEFAULT_SKELETON_TOLERANCE_M, "--skeleton-tolerance", metavar="M", min=0.0, help=help)


def retarget_option(help: str = "Map a motion on another skeleton onto the subject's: joints by name (or "
                                 "--joint-map), world bone directions kept across different rest poses, the root "
                                 "translation scaled by leg length."):
    """`--retarget`: a motion on another skeleton (pipeline.motion.plan_motion_retarget)."""
    return typer.Option(False, "--retarget", help=help)


def joint_map_option():
    """`--joint-map MAP.json`: which motion joint drives which subject joint, with --retarget."""
    return typer.Option(
        None, "--joint-map", metavar="MAP.json", show_default=False,
        help="With --retarget: a JSON object {motion joint: subject joint or null}; joints not listed go to the "
             "subject joint of the same name.")


def motion_up_option(subject: str = "the subject's is --up"):
    """`--motion-up AXIS`: the up axis of a retargeted motion's world."""
    return typer.Option("y", "--motion-up", metavar="AXIS",
                        help=f"With --retarget: the up axis of the motion's world (x, y or z); {subject}.")


def threads_option(default: int = 1, help: str = "CPU threads of torch."):
    """`--threads N`: torch's intra-op threads."""
    return typer.Option(default, "--threads", metavar="N", min=1, help=help)


PREDICTED_CHUNK_HELP = "Frames read (and predicted) at a time: the memory bound."
"""--chunk-frames of the commands that run a model over a motion (export, figure)."""


def chunk_frames_option(default: int, help: str = "Frames per time chunk (memory, and the output's zarr chunk)."):
    """`--chunk-frames N`: frames held in memory at a time (and the output's zarr chunk where it writes one)."""
    return typer.Option(default, "--chunk-frames", metavar="N", min=1, help=help)


def task_frames_option(help: str | None = None, default: int | None = None, landmark_frames: int | None = None):
    """`--task-frames N`: frames per parallel task. `help` says how the default is chosen, or
    `landmark_frames` gives the usual rule (enough time chunks for that many landmark-frames)."""
    if help is None:
        help = ("Frames per parallel task, rounded up to whole chunks. Default: enough chunks for about "
                f"{landmark_frames:,} landmark-frames (frames x landmarks).")
    return typer.Option(default, "--task-frames", metavar="N", min=1, show_default=default is not None, help=help)


def resume_option(help: str = "Continue an unfinished run with the same inputs and options (interrupted, killed, "
                               "or failed while running with --resume): finished tasks are not redone and the "
                               "store is the same as an uninterrupted run's; with other inputs or options the "
                               "run starts afresh."):
    """`--resume`: keep an interrupted run's partial output and continue it (formats.store.TaskLog)."""
    return typer.Option(False, "--resume", help=help)


def inverted_option(help: str = "The markers are printed white on black."):
    """`--inverted`: white markers on black."""
    return typer.Option(False, "--inverted", help=help)


def motion_option(help: str, required: bool = False):
    """`--motion MOTION.bvh`: a skeletal motion (`help` says on which skeleton and what for)."""
    return typer.Option(... if required else None, "--motion", metavar="MOTION.bvh", show_default=False, help=help)


def suit_option(help: str, required: bool = False):
    """`--suit SUIT.json`: the suit's markers (soma-suit JSON)."""
    return typer.Option(... if required else None, "--suit", metavar="SUIT.json", show_default=False, help=help)


def cameras_option(help: str):
    """`--cameras FILE`: a calibration in any format soma reads (`help` says what it replaces)."""
    return typer.Option(None, "--cameras", metavar="FILE", show_default=False, help=help)


def up_option(help: str, default: str | None = None, metavar: str = "x|y|z"):
    """`--up AXIS`: the up axis of a world."""
    return typer.Option(default, "--up", metavar=metavar, show_default=default is not None, help=help)


def color_scale_option(default: float | None, help: str = "Displacement (millimetres) drawn at full blue or red; "
                                                         "smaller ones blend towards near-white."):
    """`--color-scale MM`: the displacement drawn at full colour (None: chosen from the data, `help` says how)."""
    return typer.Option(default, "--color-scale", metavar="MM", min=0.001, show_default=default is not None,
                        help=help)


def snap_px_option(help: str):
    """`--snap-px PX`: how far off the UV triangles an atlas corner may lie (anatomy.atlas.DEFAULT_SNAP_PX)."""
    from soma_cli.anatomy.atlas import DEFAULT_SNAP_PX

    return typer.Option(DEFAULT_SNAP_PX, "--snap-px", metavar="PX", min=0.0, help=help)


def host_option(default: str | None, help: str):
    """`--host ADDRESS`: where a local web server listens."""
    return typer.Option(default, "--host", metavar="ADDRESS", show_default=default is not None, help=help)


def port_option(default: int | None, help: str):
    """`--port PORT`: the TCP port of a local web server (0: a free one)."""
    return typer.Option(default, "--port", metavar="PORT", min=0, max=65535, show_default=default is not None,
                        help=help)


def dictionary_option(default: str | None, help: str, metavar: str = "NAME"):
    """`--dictionary NAME`: an ArUco dictionary (an OpenCV predefined name, or where `metavar` says, a file)."""
    return typer.Option(default, "--dictionary", metavar=metavar, show_default=default is not None, help=help)


def fps_option(help: str):
    """`--fps HZ`: a frame rate where the inputs do not give one (`help` says the default)."""
    return typer.Option(None, "--fps", metavar="HZ", show_default=False, help=help)


def max_gap_option(help: str):
    """`--max-gap FRAMES`: the longest dropout filled by interpolation (the paper's tau_max)."""
    from soma_cli.capture.gaps import PAPER_MAX_GAP

    return typer.Option(PAPER_MAX_GAP, "--max-gap", metavar="FRAMES", min=0, help=help)


def model_option(help: str):
    """`-m/--model MODEL`: a model folder (soma train)."""
    return typer.Option(None, "--model", "-m", metavar="MODEL", show_default=False, help=help)


def layer_option(help: str):
    """`-l/--layer LAYER`, repeatable: skin, muscle, bone or muscles."""
    return typer.Option(None, "--layer", "-l", metavar="LAYER", show_default=False, help=help)


def frames_option(help: str):
    """`--frames START:STOP[:STEP]`: a Python slice of the frame numbers."""
    return typer.Option(None, "--frames", metavar="START:STOP[:STEP]", show_default=False, help=help)


def size_option(default: str, help: str):
    """`--size WxH`: a picture's size in pixels."""
    return typer.Option(default, "--size", metavar="WxH", help=help)


def seed_option(default: int, help: str):
    """`--seed N`: the seed of a command's random choices."""
    return typer.Option(default, "--seed", metavar="N", help=help)


def json_option(help: str):
    """`--json`: one JSON object on stdout instead of text."""
    return typer.Option(False, "--json", help=help)


RENAMED_OPTIONS: dict[tuple[str, str], str] = {
    ("export", "--view"): "--camera",  # a studio camera; figure's --view is a viewpoint
    ("export", "--source-up"): "--motion-up",
    ("export", "--subject-up"): "--up",  # the subject's world is the world of the exported meshes
    ("view", "--scale-mm"): "--color-scale",  # as export's and figure's
    ("infer", "--muscles"): "--individual-muscles",  # bind's --muscle is a layer mesh
    ("infer", "--muscle"): "--only-muscle",
    ("bind", "--muscles"): "--individual-muscles",
}
"""(command, old option) -> its new name. The old names still work, with a warning, for one release (0.2);
soma(1) lists them under RENAMED OPTIONS. Filled where a rename is made, beside nothing else."""

GLOBAL_OPTIONS_WITH_VALUE = ("--config",)


def rename_old_options(args: list[str], command_names) -> tuple[list[str], list[str]]:
    """`args` with every renamed option of its subcommand replaced by the new name -> (args, warnings).

    The subcommand is the first argument that names one (global options and --config's value come before it);
    `--old=value` keeps its value; nothing after `--` is touched."""
    args = list(args)
    warnings: list[str] = []
    position, command = 0, None
    while position < len(args):
        arg = args[position]
        if arg in GLOBAL_OPTIONS_WITH_VALUE:
            position += 2
            continue
        if not arg.startswith("-"):
            command = arg if arg in command_names else None
            break
        position += 1
    if command is None:
        return args, warnings
    for index in range(position + 1, len(args)):
        name, equals, value = args[index].partition("=")
        if name == "--":
            break
        new = RENAMED_OPTIONS.get((command, name))
        if new is not None:
            args[index] = new + equals + value
            warnings.append(f"soma {command} {name} is now {new}; the old name goes in the next release")
    return args, warnings
