"""The cost of store integrity: reading a 20-minute tracks store with and without verification.

    .venv/bin/python benchmarks/verify_cost.py [--minutes 20] [--fps 25] [--landmarks 480] [--repeats 3]
                                               [--work DIR]

The store is what `soma triangulate` writes for a capture of --minutes minutes at --fps (the tiny subject's
25 Hz) with --landmarks landmarks (the tiny suit's 120 markers x 4 corners): `points` (T, L, 3) float32,
`reproj_error` (T, L) float32, `n_views` (T, L) int16, time chunks of 64 frames (triangulate's default).
The values are seeded smooth trajectories with 0.2 mm noise, about a third of the landmarks not seen in
each frame (NaN, as in a real capture), so the chunks compress as real ones do. Two copies are written:

- "without": as soma wrote stores before issue 19: zarr's default codecs (Zstd), no crc32c, no integrity
  record, read as open_store read them then (a plain zarr LocalStore, the schema validated);
- "with": as soma writes them now (soma_cli.formats.store.create_store: Zstd then zarr's crc32c codec, the
  integrity record), read through `open_store` (soma_cli.formats.store.CheckedStore: every chunk's
  presence and checksum checked as it is read, then zarr's codec checks the checksum again).

Rows (best of --repeats rounds, the rows interleaved within each round so that a change in the machine's
load hits them alike): each reads every array in full, as soma filter and residuals read a tracks store,
wall seconds and CPU seconds (this process, all threads). Then `soma info --verify`'s `verify_store`
(every chunk read and its checksum checked, nothing decoded) on the "with" copy. The last line prints the
ratio with / without; the issue's target is at most 1.10.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_RATIO = 1.10
CHUNK_FRAMES = 64


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def synthetic_tracks(n_frames: int, n_landmarks: int, seed: int = 0):
    """(points, reproj_error, n_views) of one time chunk generator: yields (start, stop, arrays)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-0.5, 0.5, (n_landmarks, 3)).astype(np.float32) + np.float32([0, 1, 0])
    phase = rng.uniform(0, 2 * np.pi, (n_landmarks, 1)).astype(np.float32)
    for start in range(0, n_frames, CHUNK_FRAMES):
        stop = min(n_frames, start + CHUNK_FRAMES)
        t = np.arange(start, stop, dtype=np.float32)[:, None] / 25.0
        sway = 0.05 * np.sin(0.7 * t + phase.T)  # (frames, L)
        points = base[None] + sway[..., None] + rng.normal(0, 2e-4, (stop - start, n_landmarks, 3)).astype(
            np.float32)
        seen = rng.random((stop - start, n_landmarks)) > 0.33
        points[~seen] = np.nan
        error = np.where(seen, rng.gamma(2.0, 0.15, seen.shape), np.nan).astype(np.float32)
        views = np.where(seen, rng.integers(2, 7, seen.shape), 0).astype(np.int16)
        yield start, stop, {"points": points, "reproj_error": error, "n_views": views}


def write_current(path: Path, n_frames: int, n_landmarks: int) -> None:
    from soma_cli.formats.store import create_store

    attrs = {"fps": 25.0, "n_markers": n_landmarks // 4, "landmarks": n_landmarks}
    with create_store(path, "tracks", attrs=attrs) as writer:
        arrays = {"points": writer.create_array("points", (n_frames, n_landmarks, 3),
                                                chunks=(CHUNK_FRAMES, n_landmarks, 3), fill_value=np.nan),
                  "reproj_error": writer.create_array("reproj_error", (n_frames, n_landmarks),
                                                      chunks=(CHUNK_FRAMES, n_landmarks), fill_value=np.nan),
                  "n_views": writer.create_array("n_views", (n_frames, n_landmarks),
                                                 chunks=(CHUNK_FRAMES, n_landmarks), fill_value=0)}
        for start, stop, values in synthetic_tracks(n_frames, n_landmarks):
            for name, array in arrays.items():
                array[start:stop] = values[name]


def write_unverified(path: Path, n_frames: int, n_landmarks: int) -> None:
    """The same arrays as soma wrote them before: zarr's defaults, no crc32c, no record."""
    import zarr

    group = zarr.open_group(zarr.storage.LocalStore(path), mode="w", zarr_format=3)
    specs = {"points": ((n_frames, n_landmarks, 3), (CHUNK_FRAMES, n_landmarks, 3), "float32", np.nan),
             "reproj_error": ((n_frames, n_landmarks), (CHUNK_FRAMES, n_landmarks), "float32", np.nan),
             "n_views": ((n_frames, n_landmarks), (CHUNK_FRAMES, n_landmarks), "int16", 0)}
    arrays = {name: group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill)
              for name, (shape, chunks, dtype, fill) in specs.items()}
    for start, stop, values in synthetic_tracks(n_frames, n_landmarks):
        for name, array in arrays.items():
            array[start:stop] = values[name]
    group.attrs.update({"soma_kind": "tracks", "soma_complete": True, "fps": 25.0, "n_markers": n_landmarks // 4,
                        "landmarks": n_landmarks})


def read_plain(path: Path) -> int:
    """As open_store read a store before issue 19: a plain LocalStore, the schema validated, no checks."""
    import zarr

    from soma_cli.formats.store import validate

    group = zarr.open_group(zarr.storage.LocalStore(path, read_only=True), mode="r")
    validate(group, "tracks", path)
    return sum(group[name][...].nbytes for name in ("points", "reproj_error", "n_views"))


def read_verified(path: Path) -> int:
    from soma_cli.formats.store import open_store

    store = open_store(path, "tracks")
    return sum(store[name][...].nbytes for name in ("points", "reproj_error", "n_views"))


def timed(function, path: Path) -> tuple[float, float, int]:
    wall, cpu = time.perf_counter(), cpu_seconds()
    size = function(path)
    return time.perf_counter() - wall, cpu_seconds() - cpu, size


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--fps", type=float, default=25.0)
    parser.add_argument("--landmarks", type=int, default=480)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--work", type=Path, default=None, help="Folder for the two stores (default: a temporary "
                                                                   "one, removed at the end).")
    args = parser.parse_args(argv)

    from soma_cli.formats.store import size_on_disk, verify_store

    n_frames = int(round(args.minutes * 60 * args.fps))
    work = args.work or Path(tempfile.mkdtemp(prefix="soma-verify-cost-"))
    work.mkdir(parents=True, exist_ok=True)
    stores = {"without": work / "unverified.tracks.zarr", "with": work / "verified.tracks.zarr"}
    try:
        for path in stores.values():
            shutil.rmtree(path, ignore_errors=True)
        started = time.perf_counter()
        write_unverified(stores["without"], n_frames, args.landmarks)
        write_current(stores["with"], n_frames, args.landmarks)
        print(f"{n_frames} frames x {args.landmarks} landmarks ({args.minutes:g} min at {args.fps:g} Hz), "
              f"{-(-n_frames // CHUNK_FRAMES)} time chunks; on disk "
              f"{size_on_disk(stores['without']) / 2**20:.1f} MiB without, "
              f"{size_on_disk(stores['with']) / 2**20:.1f} MiB with the checksums "
              f"(both written in {time.perf_counter() - started:.0f} s)", flush=True)
        readers = {"without": read_plain, "with": read_verified}
        best = {name: (np.inf, np.inf) for name in readers}
        size = 0
        for name, reader in readers.items():  # warm the page cache and the imports once
            reader(stores[name])
        for _ in range(args.repeats):
            for name, reader in readers.items():
                wall, cpu, size = timed(reader, stores[name])
                best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
        verify = min(timed(lambda p: verify_store(p)["bytes"], stores["with"])[:2] for _ in range(args.repeats))
        print(f"{'row':<42} {'wall s':>8} {'CPU s':>8} {'MB/s (wall)':>12}")
        for name in readers:
            wall, cpu = best[name]
            label = f"read every array, {name} verification"
            print(f"{label:<42} {wall:8.3f} {cpu:8.3f} {size / 1e6 / wall:12.0f}")
        print(f"{'soma info --verify (verify_store)':<42} {verify[0]:8.3f} {verify[1]:8.3f}")
        ratio_wall = best["with"][0] / best["without"][0]
        ratio_cpu = best["with"][1] / best["without"][1]
        verdict = "within" if ratio_wall <= TARGET_RATIO else "OVER"
        print(json.dumps({"ratio_wall": round(ratio_wall, 3), "ratio_cpu": round(ratio_cpu, 3),
                          "target": TARGET_RATIO, "frames": n_frames, "landmarks": args.landmarks}))
        print(f"with / without verification: {ratio_wall:.3f} wall, {ratio_cpu:.3f} CPU ({verdict} the target "
              f"{TARGET_RATIO:.2f})")
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
