"""Residuals stores as a training ResidualSource (soma_cli.model.training), read one time chunk at a time.

`StoreResiduals` cuts a residuals store (soma residuals) into chunks of consecutive frames along the
store's own time chunking (the `delta` array's chunk length, so each read touches whole zarr chunks) and
reads a chunk only when training asks for it: memory is bounded by the training buffer, not by the shot.

A store without the optional `transforms` array gets them from its pose: forward kinematics of the stored
6D local rotations with the bind skeleton's OFFSETs and the stored root translation, relative to the bind
pose. That equals what soma residuals writes unless the BVH had position channels on non-root joints
(those are not kept in a residuals store), which is why soma residuals always writes `transforms`.

`canonical_arrays` is the one reading of a canonical store that train and infer share: the digest the
model records (`canonical_digest`) is of exactly these arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from soma_cli.errors import InputError


def canonical_arrays(store) -> dict[str, np.ndarray]:
    """Every schema array of an open canonical store -> {name: numpy array} (as stored)."""
    from soma_cli.formats.store import SCHEMAS

    return {name: store.read(name) for name in SCHEMAS["canonical"].arrays if name in store}


def residuals_mismatch(store, canonical_store) -> str | None:
    """Why residuals store `store` was not made with canonical store `canonical_store`, or None.

    Checks the landmark count (delta's L against p_bind's), the joint names (attribute joint_names of both),
    the pose-feature width 9 (J - 1) and, when the store records it (attribute canonical_digest), the digest
    of the template it was made with."""
    n_landmarks = int(store["delta"].shape[1])
    bound = int(canonical_store["p_bind"].shape[0])
    if n_landmarks != bound:
        return (f"{n_landmarks} landmarks ({n_landmarks // 4} markers), the canonical store {canonical_store.path} "
                f"binds {bound} ({bound // 4} markers)")
    names = list(store.attrs.get("joint_names") or [])
    bind_names = list(canonical_store.attrs.get("joint_names") or [])
    if names != bind_names:
        for j, (a, b) in enumerate(zip(names, bind_names)):
            if a != b:
                return f"joint {j} is {a!r}, in the canonical store {canonical_store.path} {b!r}"
        return (f"{len(names)} joints, the canonical store {canonical_store.path} has {len(bind_names)}")
    n_features = int(store["features"].shape[1])
    if n_features != 9 * (len(bind_names) - 1):
        return f"{n_features} pose features, {len(bind_names)} joints need {9 * (len(bind_names) - 1)}"
    made_with = store.attrs.get("canonical_digest")  # written by soma residuals; absent in older stores
    if isinstance(made_with, str):
        from soma_cli.model.checkpoint import canonical_digest

        found = canonical_digest(canonical_arrays(canonical_store))
        if made_with != found:
            return (f"made with another canonical template (digest {made_with[:12]}; {canonical_store.path} is "
                    f"{found[:12]}): another subject's, or another binding of this one")
    return None


class StoreResiduals:
    """A ResidualSource over one residuals store (see the module docstring).

    canonical_store: the open canonical store the residuals belong to (checked with `residuals_mismatch`;
    InputError naming the store otherwise); its skeleton is used when the store has no `transforms`."""

    def __init__(self, path, canonical_store, chunk_frames: int | None = None):
        from soma_cli.formats.store import open_store

        self.path = Path(path)
        self.name = str(path)
        self.store = open_store(self.path, "residuals")
        problem = residuals_mismatch(self.store, canonical_store)
        if problem is not None:
            raise InputError(f"{self.path}: not residuals of the template {canonical_store.path}: {problem}; "
                             "train on residuals made with this --bind store (soma residuals --bind)")
        n_frames = int(self.store["delta"].shape[0])
        step = int(chunk_frames or self.store["delta"].chunks[0] or n_frames or 1)
        self.starts = list(range(0, n_frames, max(1, step)))
        self.stops = self.starts[1:] + [n_frames]
        self.has_transforms = "transforms" in self.store
        if not self.has_transforms:
            self.parents = canonical_store.read("joint_parents").astype(np.int64)
            self.bind_offsets = canonical_store.read("joint_offsets").astype(np.float64)
            self.bind_world = canonical_store.read("bind_transforms").astype(np.float64)

    def chunk_lengths(self) -> list[int]:
        return [b - a for a, b in zip(self.starts, self.stops)]

    def read_chunk(self, index: int):
        from soma_cli.model.training import ResidualChunk

        frames = slice(self.starts[index], self.stops[index])
        features = self.store["features"][frames]
        delta = self.store["delta"][frames]
        mask = self.store["mask"][frames]
        if self.has_transforms:
            transforms = self.store["transforms"][frames]
        else:
            transforms = self._transforms(self.store["pose6d"][frames], self.store["root_translation"][frames])
        return ResidualChunk(np.asarray(features, np.float32), np.asarray(delta, np.float32),
                             np.asarray(mask, bool), np.asarray(transforms, np.float32))

    def _transforms(self, pose6d, root_translation) -> np.ndarray:
        """(S, J, 6) local rotations, (S, 3) root positions -> (S, J, 4, 4) relative to the bind pose."""
        from soma_cli.body.kinematics import forward_kinematics
        from soma_cli.body.lbs import relative_transforms
        from soma_cli.body.rotations import rot6d_to_matrix

        rotations = rot6d_to_matrix(np.asarray(pose6d, np.float64))
        translations = np.broadcast_to(self.bind_offsets, rotations.shape[:2] + (3,)).copy()
        translations[:, 0] = root_translation
        return relative_transforms(forward_kinematics(self.parents, rotations, translations), self.bind_world)


def open_residuals(paths, canonical_store) -> list[StoreResiduals]:
    """Residuals stores -> StoreResiduals, every store checked against the template before any is used
    (no torch import: a command can refuse bad inputs fast). `ChainedResiduals` joins them for training."""
    return [StoreResiduals(p, canonical_store) for p in paths]
