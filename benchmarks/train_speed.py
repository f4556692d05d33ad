"""Training throughput (frames/s) of soma's two U-Nets with the paper's energies, at full size and at the
demo preset's size, on this machine's CPU.

    .venv/bin/python benchmarks/train_speed.py [--steps N] [--threads N] [--sizes full,demo] [--profile]
                                               [--malloc-defaults]

Templates (as benchmarks/infer_speed.py builds them, nothing rendered): the full MakeHuman body of soma synth
(12,262 vertices) with the studio preset's 2,310 markers, and the body decimated to the demo preset's 6,000
vertices with its 110 markers; muscle and bone layers 1 and 2 cm under the skin along the vertex normals.
Data: the pose features and transforms of a seeded squats shot, canonical residuals ~ N(0, 5 mm) at the
landmarks with 20% missing. The paper's defaults: the U-Net (512, 1024, 1024), batch 128, Adam lr 1e-4,
gradient clipping 1.0, LossWeights() (every energy on). The networks predict through soma train's output
basis (soma_cli.model.basis, all bound landmarks as controls).

The rows run in rounds: in each round every row takes one step on the same batch, one after the other, so
that a machine whose speed drifts during the run (other load, a burstable virtual CPU: on the development
machine the same row's best step varied by 1.5x between runs minutes apart) slows all rows of a round
alike. Round 0 is an untimed warm-up; --steps rounds are timed. Per row: the best step's seconds and
frames/s by the wall clock and its CPU seconds and frames per CPU second (all threads), and "vs networks
only", the median over the rounds of the networks' CPU seconds over the row's in the same round. The
process keeps the memory it frees for reuse as soma train does (soma_cli.runtime.memory.keep_freed_memory);
--malloc-defaults measures glibc's defaults instead. Rows:
- "networks only": the two networks forward, a sum of squares of their outputs backward, clipping and Adam:
  the floor that no choice of energies can beat;
- "E_total (soma train)": the same step with soma train's objective (losses.SomaObjective with its E_mag
  weight and its priors on --prior-frames of each batch) as the loss, split into its parts (network
  forward, objective forward, backward through both, clipping + Adam);
- "E_total (all energies)": the paper's objective, every prior on every frame of the batch;
- "E_total, --ablate physics": the objective without E_bi, E_stretch and E_vol;
- "training.train (1 epoch)": soma train's own loop (`model.training.train`, what `soma train` runs, with
  its limb recombination) on a fresh model each round, one epoch of two batches, the first untimed.
Then the parts of an all-energies step, the
CPU seconds of each energy alone (forward + backward of the objective with only that energy's weights on, on
fixed displacement fields; E_vol's skin->muscle and muscle->bone pairs apart), with --profile torch's
operator profile of one all-energies step, and last whether soma train's step (objective and loop) at demo
size reaches TARGET_RATIO of the networks' speed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from infer_speed import body_template, squats_pose  # noqa: E402 - the benchmark's sibling

from soma_cli.model.schedule import PRIOR_FRAMES, RECOMBINE_FRACTION  # noqa: E402 - soma train's defaults
from soma_cli.model.weights import SOMA_WEIGHTS  # noqa: E402
from soma_cli.runtime.memory import keep_freed_memory  # noqa: E402

SIZES = {"full": (None, 2310), "demo": (6000, 110)}  # name -> (vertices (None: full), markers), soma synth presets
TARGET_RATIO = 0.7  # soma train's step at demo size, at least this fraction of the networks' own speed
RESIDUAL_MM = 5.0
MISSING = 0.2


def training_data(template: dict, n_frames: int, seed: int = 0):
    """features (T, P), delta (T, L, 3) m (NaN = missing), mask (T, L), transforms (T, J, 4, 4)."""
    features, transforms = squats_pose(template, n_frames, seed)
    rng = np.random.default_rng(seed)
    n_landmarks = len(template["marker_face"])
    delta = rng.normal(0, RESIDUAL_MM / 1000, (n_frames, n_landmarks, 3))
    mask = rng.random((n_frames, n_landmarks)) >= MISSING
    delta[~mask] = np.nan
    return features, delta, mask, transforms


def new_model(template: dict, weights, seed: int = 0):
    """A freshly initialised SomaModel (training mode), its Adam optimiser and ModelConfig."""
    import torch

    from soma_cli.formats.store import SCHEMAS
    from soma_cli.model import checkpoint

    from soma_cli.model.basis import output_basis

    arrays = {k: v for k, v in template.items() if k in SCHEMAS["canonical"].arrays}
    names = template["joint_names"]
    basis, _, _ = output_basis(arrays, np.flatnonzero(np.asarray(arrays["marker_face"]) >= 0))
    config = checkpoint.ModelConfig("unet", 9 * (len(names) - 1), int(template["skin"].shape[0]), names,
                                    checkpoint.canonical_digest(arrays), weights.to_dict(),
                                    n_controls=int(basis.shape[1]), basis_nnz=int(basis.nnz))
    model = checkpoint.build_model(config, seed=seed).train()
    model.set_basis(basis)
    return model, torch.optim.Adam(model.parameters(), lr=1e-4), config


def batch_tensors(data, frames: slice):
    import torch

    features, delta, mask, transforms = data
    return (torch.as_tensor(features[frames], dtype=torch.float32), torch.as_tensor(delta[frames], dtype=torch.float32),
            torch.as_tensor(mask[frames]), torch.as_tensor(transforms[frames], dtype=torch.float32))


def network_step(model, optimizer, loss, data, batch_size: int):
    """step(k) -> one training step on batch k: {"net", "loss", "backward", "update", "step"} wall seconds
    and "cpu" (CPU seconds of the step, all threads). loss(d_musc, d_res, delta, mask, transforms) -> scalar."""
    import torch

    params = [p for p in model.parameters() if p.requires_grad]

    def step(k: int) -> dict:
        features, delta, mask, transforms = batch_tensors(data, slice(k * batch_size, (k + 1) * batch_size))
        cpu, t0 = time.process_time(), time.perf_counter()
        d_musc, d_res = model(features)
        t1 = time.perf_counter()
        total = loss(d_musc, d_res, delta, mask, transforms)
        t2 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        t4, cpu = time.perf_counter(), time.process_time() - cpu
        return {"net": t1 - t0, "loss": t2 - t1, "backward": t3 - t2, "update": t4 - t3, "step": t4 - t0, "cpu": cpu}

    return step


ENERGIES = ("data", "smooth", "bi", "stretch", "tang", "vol_skin", "vol_muscle")  # groups of LossWeights names


def energy_costs(template: dict, data, batch_size: int, repeats: int = 1) -> dict[str, tuple[float, float]]:
    """CPU seconds of each energy alone (both layers; E_vol's two layer pairs apart, the muscle->bone one
    includes posing both layers; the paper's weights, all others 0): forward and backward
    of the objective on fixed displacement fields laid out as the networks return them in training
    (vertex-major views) -> {energy: (forward s, backward s)}, best of `repeats`."""
    import torch

    from soma_cli.model.losses import LossWeights, SomaObjective

    n_vertices = template["skin"].shape[0]
    _, delta, mask, transforms = batch_tensors(data, slice(0, batch_size))
    generator = torch.Generator().manual_seed(0)
    bases = [(torch.randn((n_vertices, 3, batch_size), generator=generator) * 1e-3).requires_grad_()
             for _ in range(2)]
    defaults = LossWeights().to_dict()
    costs = {}
    for energy in ENERGIES:
        weights = LossWeights(**{k: (v if k == energy or k.startswith(energy + "_") else 0.0)
                                 for k, v in defaults.items()})
        objective = SomaObjective(template, weights)
        best = (np.inf, np.inf)
        for _ in range(repeats):
            d_musc, d_res = (b.permute(2, 0, 1) for b in bases)
            start = time.process_time()
            total, _ = objective(d_musc, d_res, delta, mask, transforms)
            middle = time.process_time()
            total.backward()
            end = time.process_time()
            best = min(best, (middle - start, end - middle), key=sum)
        costs[energy] = best
    return costs


def train_loop_step(template: dict, data, batch_size: int):
    """step(k) -> soma train's loop (training.train, a fresh model, one epoch of batches k - 1 and k; the first
    untimed, it also builds the objective) -> {"step": wall seconds of batch k, "cpu": its CPU seconds,
    "first": wall seconds of the objective setup and batch k - 1}."""
    from soma_cli.formats.store import SCHEMAS
    from soma_cli.model.training import InMemoryResiduals, train

    arrays = {k: v for k, v in template.items() if k in SCHEMAS["canonical"].arrays}
    features, delta, mask, transforms = data

    def step(k: int) -> dict:
        model, _, config = new_model(template, SOMA_WEIGHTS)
        frames = slice((k - 1) * batch_size, (k + 1) * batch_size)
        source = InMemoryResiduals(features[frames], delta[frames], mask[frames], transforms[frames],
                                   chunk_frames=2 * batch_size)
        stamps = [(time.perf_counter(), time.process_time())]

        def on_event(event):
            if event.kind == "batch":
                stamps.append((time.perf_counter(), time.process_time()))

        train(model, source, arrays, config, epochs=1, batch_size=batch_size, progress_callback=on_event,
              prior_frames=PRIOR_FRAMES, recombine=RECOMBINE_FRACTION)
        gaps = np.diff(np.array(stamps), axis=0)
        return {"step": float(gaps[-1, 0]), "cpu": float(gaps[-1, 1]), "first": float(gaps[0, 0])}

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2, help="timed steps per row (default 2)")
    parser.add_argument("--batch-size", type=int, default=128, help="frames per batch (default 128, the paper's)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: soma train's default)")
    parser.add_argument("--sizes", default="full,demo", help="template sizes to run, of full, demo (default both)")
    parser.add_argument("--profile", action="store_true", help="print torch's operator profile of one all-energies "
                                                               "step at the first size")
    parser.add_argument("--malloc-defaults", action="store_true", help="leave glibc's malloc at its defaults "
                        "instead of soma train's keep_freed_memory (to measure what that gains)")
    args = parser.parse_args()
    import torch

    from soma_cli.commands.train import DEFAULT_THREADS
    from soma_cli.model.losses import LossWeights, SomaObjective, ablate

    threads = args.threads or DEFAULT_THREADS
    torch.set_num_threads(threads)
    kept = False if args.malloc_defaults else keep_freed_memory()  # as soma train does
    sizes = args.sizes.split(",")
    frames = (args.steps + 1) * args.batch_size
    print(f"torch threads {threads}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; batch "
          f"{args.batch_size}, {args.steps} rounds of one timed step per row after a warm-up round; freed memory "
          f"{'kept for reuse (soma train)' if kept else 'returned to the kernel (glibc defaults)'}")
    rows, splits, energies = [], {}, {}
    for size in sizes:
        n_vertices, n_markers = SIZES[size]
        started = time.perf_counter()
        template = body_template(n_vertices, n_markers)
        data = training_data(template, frames)
        label = f"{size} ({template['skin'].shape[0]} vertices, {4 * n_markers} landmarks)"
        print(f"{label}: template and data in {time.perf_counter() - started:.0f} s")

        steppers, setups = {}, {}
        model, optimizer, _ = new_model(template, LossWeights())
        steppers["networks only"] = network_step(model, optimizer,
                                                 lambda dm, dr, *_: (dm ** 2).sum() + (dr ** 2).sum(), data,
                                                 args.batch_size)
        for name, weights, prior_frames in (
                ("E_total (soma train)", SOMA_WEIGHTS, PRIOR_FRAMES),
                ("E_total (all energies)", LossWeights(), None),
                ("E_total, --ablate physics", ablate(LossWeights(), "physics"), None)):
            started = time.perf_counter()
            objective = SomaObjective(template, weights, prior_frames=prior_frames)
            setups[name] = time.perf_counter() - started
            model, optimizer, _ = new_model(template, weights)
            steppers[name] = network_step(model, optimizer, lambda *a, o=objective: o(*a)[0], data, args.batch_size)
            if args.profile and name.startswith("E_total (soma") and size == sizes[0]:
                profiled = steppers[name]
        steppers["training.train (1 epoch)"] = train_loop_step(template, data, args.batch_size)
        # rounds: every row takes one step on the same batch in turn, so that a machine whose speed drifts
        # (other load, a burstable CPU) slows all rows of a round alike; round 0 is the untimed warm-up
        timed = {name: [] for name in steppers}
        for k in range(args.steps + 1):
            for name, step in steppers.items():
                if name.startswith("training.train") and k == 0:
                    continue  # the loop's own first batch is its warm-up
                result = step(k)
                if k > 0:
                    timed[name].append(result)
        floor_cpu = [t["cpu"] for t in timed["networks only"]]
        for name, steps in timed.items():
            best = min(steps, key=lambda t: t["step"])
            ratio = float(np.median([f / t["cpu"] for f, t in zip(floor_cpu, steps)]))
            rows.append((label, name, best["step"], best["cpu"], ratio))
            if name.startswith("E_total"):
                splits[label, name] = (best, setups[name])
        splits[label, "training.train (1 epoch)"] = (None, min(t["first"] for t in timed["training.train (1 epoch)"]))
        if args.profile and size == sizes[0]:
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU]) as prof:
                profiled(0)
            profile_table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)
        energies[label] = energy_costs(template, data, args.batch_size)

    print(f"\n{'template':<38} {'row':<27} {'s/step':>7} {'frames/s':>9} {'CPU s':>6} {'frames/CPU-s':>13} "
          f"{'vs networks only':>17}")
    print("-" * 122)
    for label, name, seconds, cpu, ratio in rows:
        print(f"{label:<38} {name:<27} {seconds:>7.2f} {args.batch_size / seconds:>9.1f} {cpu:>6.2f} "
              f"{args.batch_size / cpu:>13.1f} {ratio:>16.2f}x")
    print("(s/step, frames/s, CPU s, frames/CPU-s: the row's best step; vs networks only: the median over the "
          "rounds of the networks' CPU seconds / the row's, in the same round)")
    print("\nwhere an all-energies step goes (wall seconds of the best step):")
    for (label, name), (best, setup_s) in splits.items():
        if best is None:
            print(f"  {label}, {name}: objective setup + first batch {setup_s:.1f} s")
            continue
        print(f"  {label}, {name}: networks forward {best['net']:.2f}, objective forward {best['loss']:.2f}, "
              f"backward {best['backward']:.2f}, clip + Adam {best['update']:.2f} (objective setup {setup_s:.1f})")
    print(f"\neach energy alone, both layers, batch {args.batch_size} (CPU seconds: forward + backward):")
    for label, costs in energies.items():
        cells = ", ".join(f"{energy} {f:.2f}+{b:.2f}" for energy, (f, b) in costs.items())
        print(f"  {label}: {cells}")
    if args.profile:
        print(f"\ntorch profile of one all-energies step, {sizes[0]} size:\n{profile_table}")
    if "demo" in sizes:  # the learning issue's target, read off the rows above
        ratios = {name: ratio for label, name, _, _, ratio in rows if label.startswith("demo")}
        worst = min(ratios["E_total (soma train)"], ratios["training.train (1 epoch)"])
        print(f"\ndemo size, soma train's step vs the networks alone: objective {ratios['E_total (soma train)']:.2f}x, "
              f"loop {ratios['training.train (1 epoch)']:.2f}x; target at least {TARGET_RATIO}x: "
              f"{'met' if worst >= TARGET_RATIO else 'NOT met'}")


if __name__ == "__main__":
    main()
