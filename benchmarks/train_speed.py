"""Training throughput (frames/s) of soma's two U-Nets with the paper's energies, at full size and at the
demo preset's size, on this machine's CPU.

    .venv/bin/python benchmarks/train_speed.py [--steps N] [--threads N] [--sizes full,demo] [--profile]

Templates (as benchmarks/infer_speed.py builds them, nothing rendered): the full MakeHuman body of soma synth
(12,262 vertices) with the studio preset's 2,310 markers, and the body decimated to the demo preset's 6,000
vertices with its 110 markers; muscle and bone layers 1 and 2 cm under the skin along the vertex normals.
Data: the pose features and transforms of a seeded squats shot, canonical residuals ~ N(0, 5 mm) at the
landmarks with 20% missing. The paper's defaults: the U-Net (512, 1024, 1024), batch 128, Adam lr 1e-4,
gradient clipping 1.0, LossWeights() (every energy on). The networks predict through soma train's output
basis (soma_cli.model.basis, all bound landmarks as controls).

Rows per size, over --steps timed steps after one untimed warm-up step (the best step): seconds and
frames/s by the wall clock, and CPU seconds and frames per CPU second (all threads; on a machine shared with
other work the wall clock says more about the others than about soma):
- "networks only": the two networks forward, a sum of squares of their outputs backward, clipping and Adam:
  the floor that no choice of energies can beat;
- "E_total (soma train)": the same step with soma train's objective (losses.SomaObjective with its E_mag
  weight and its priors on --prior-frames of each batch) as the loss, split into its parts (network
  forward, objective forward, backward through both, clipping + Adam);
- "E_total (all energies)": the paper's objective, every prior on every frame of the batch;
- "E_total, --ablate physics": the objective without E_bi, E_stretch and E_vol;
- "training.train (1 epoch)": soma train's own loop (`model.training.train`, what `soma train` runs) on
  --steps + 1 batches, the first batch untimed.
Then each row's frames per CPU second relative to "networks only", the parts of an all-energies step, the
CPU seconds of each energy alone (forward + backward of the objective with only that energy's weights on, on
fixed displacement fields; E_vol's skin->muscle and muscle->bone pairs apart), and with --profile torch's
operator profile of one all-energies step.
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

SIZES = {"full": (None, 2310), "demo": (6000, 110)}  # name -> (vertices (None: full), markers), soma synth presets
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


def timed_steps(model, optimizer, loss, data, batch_size: int, steps: int) -> list[dict]:
    """One warm-up step then `steps` timed ones -> per timed step {"net", "loss", "backward", "update",
    "step"} wall seconds and "cpu" (CPU seconds of the step, all threads). loss(d_musc, d_res, delta, mask,
    transforms) -> scalar tensor."""
    import torch

    params = [p for p in model.parameters() if p.requires_grad]
    times = []
    for k in range(steps + 1):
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
        if k > 0:
            times.append({"net": t1 - t0, "loss": t2 - t1, "backward": t3 - t2, "update": t4 - t3, "step": t4 - t0,
                          "cpu": cpu})
    return times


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


def train_loop_rate(template: dict, data, batch_size: int, steps: int) -> tuple[float, float, float]:
    """soma train's loop (training.train, one epoch of steps + 1 batches) -> (best wall seconds per timed
    batch, its CPU seconds, wall seconds to build the objective and run the first batch)."""
    from soma_cli.formats.store import SCHEMAS
    from soma_cli.model.training import InMemoryResiduals, train

    model, _, config = new_model(template, SOMA_WEIGHTS)
    arrays = {k: v for k, v in template.items() if k in SCHEMAS["canonical"].arrays}
    n = (steps + 1) * batch_size
    features, delta, mask, transforms = data
    source = InMemoryResiduals(features[:n], delta[:n], mask[:n], transforms[:n], chunk_frames=n)
    stamps = [(time.perf_counter(), time.process_time())]

    def on_event(event):
        if event.kind == "batch":
            stamps.append((time.perf_counter(), time.process_time()))

    train(model, source, arrays, config, epochs=1, batch_size=batch_size, progress_callback=on_event,
          prior_frames=PRIOR_FRAMES, recombine=RECOMBINE_FRACTION)
    gaps = np.diff(np.array(stamps), axis=0)
    best = 1 + int(np.argmin(gaps[1:, 0]))
    return float(gaps[best, 0]), float(gaps[best, 1]), float(gaps[0, 0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2, help="timed steps per row (default 2)")
    parser.add_argument("--batch-size", type=int, default=128, help="frames per batch (default 128, the paper's)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: soma train's default)")
    parser.add_argument("--sizes", default="full,demo", help="template sizes to run, of full, demo (default both)")
    parser.add_argument("--profile", action="store_true", help="print torch's operator profile of one all-energies "
                                                               "step at the first size")
    args = parser.parse_args()
    import torch

    from soma_cli.commands.train import DEFAULT_THREADS
    from soma_cli.model.losses import LossWeights, SomaObjective, ablate

    threads = args.threads or DEFAULT_THREADS
    torch.set_num_threads(threads)
    sizes = args.sizes.split(",")
    frames = (args.steps + 1) * args.batch_size
    print(f"torch threads {threads}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}; batch "
          f"{args.batch_size}, {args.steps} timed steps per row after a warm-up step")
    rows, splits, energies = [], {}, {}
    for size in sizes:
        n_vertices, n_markers = SIZES[size]
        started = time.perf_counter()
        template = body_template(n_vertices, n_markers)
        data = training_data(template, frames)
        label = f"{size} ({template['skin'].shape[0]} vertices, {4 * n_markers} landmarks)"
        print(f"{label}: template and data in {time.perf_counter() - started:.0f} s")

        model, optimizer, _ = new_model(template, LossWeights())
        plain = timed_steps(model, optimizer, lambda dm, dr, *_: (dm ** 2).sum() + (dr ** 2).sum(), data,
                            args.batch_size, args.steps)
        best = min(plain, key=lambda t: t["step"])
        rows.append((label, "networks only", best["step"], best["cpu"]))
        for name, weights, prior_frames in (
                ("E_total (soma train)", SOMA_WEIGHTS, PRIOR_FRAMES),
                ("E_total (all energies)", LossWeights(), None),
                ("E_total, --ablate physics", ablate(LossWeights(), "physics"), None)):
            started = time.perf_counter()
            objective = SomaObjective(template, weights, prior_frames=prior_frames)
            setup_s = time.perf_counter() - started
            model, optimizer, _ = new_model(template, weights)
            steps = timed_steps(model, optimizer, lambda *a: objective(*a)[0], data, args.batch_size, args.steps)
            best = min(steps, key=lambda t: t["step"])
            rows.append((label, name, best["step"], best["cpu"]))
            splits[label, name] = (best, setup_s)
            if args.profile and name.startswith("E_total (soma") and size == sizes[0]:
                from torch.profiler import ProfilerActivity, profile

                with profile(activities=[ProfilerActivity.CPU]) as prof:
                    timed_steps(model, optimizer, lambda *a: objective(*a)[0], data, args.batch_size, 0)
                profile_table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20)
        loop_s, loop_cpu, first_s = train_loop_rate(template, data, args.batch_size, args.steps)
        rows.append((label, "training.train (1 epoch)", loop_s, loop_cpu))
        splits[label, "training.train (1 epoch)"] = (None, first_s)
        energies[label] = energy_costs(template, data, args.batch_size)

    print(f"\n{'template':<38} {'row':<27} {'s/step':>7} {'frames/s':>9} {'CPU s':>6} {'frames/CPU-s':>13} "
          f"{'vs networks only':>17}")
    print("-" * 122)
    floor = {label: cpu for label, name, _, cpu in rows if name == "networks only"}
    for label, name, seconds, cpu in rows:
        print(f"{label:<38} {name:<27} {seconds:>7.2f} {args.batch_size / seconds:>9.1f} {cpu:>6.2f} "
              f"{args.batch_size / cpu:>13.1f} {floor[label] / cpu:>16.2f}x")
    print("(vs networks only: frames per CPU second relative to that row's; wall times suffer from other load)")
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


if __name__ == "__main__":
    main()
