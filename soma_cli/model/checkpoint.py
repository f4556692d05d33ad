"""The model folder and training checkpoints: JSON + safetensors only, so loading never unpickles.

Model folder (what `train` writes and `infer` / `eval` read):
    config.json           ModelConfig: architecture, sizes, loss weights, skeleton joint names,
                          canonical-store digest, training record
    weights.safetensors   the SomaModel state dict (parameters and BatchNorm buffers)

Training checkpoint (one folder per completed epoch, see training.py):
    weights.safetensors   the model state dict
    optimizer.safetensors every tensor of the Adam state, keys "state.<param index>.<name>"
    optimizer.json        the rest of the optimizer state dict (param groups, non-tensor entries)
    state.json            completed epochs, loss history, hyper-parameters, the ModelConfig, and the sha256 of
                          the two safetensors files (written last: its presence marks the checkpoint complete)

config.json records the sha256 of weights.safetensors ("weights_sha256", beside the ModelConfig's fields):
loading refuses weights whose bytes are not the ones written (a flipped bit, a truncated copy, a file from
another model). Folders written before soma recorded it load without the check, with a warning. Files are
written with the permissions the umask gives, as every other output.

A pickle anywhere (weights.pt, a renamed pickle, a wrong-shaped tensor) is refused with InputError before
anything is built from it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from soma_cli.errors import InputError, read_error, write_error

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "weights.safetensors"
OPTIMIZER_TENSORS_FILE = "optimizer.safetensors"
OPTIMIZER_JSON_FILE = "optimizer.json"
STATE_FILE = "state.json"
MODEL_FORMAT = "soma-model"
MODEL_FORMAT_VERSION = 2  # 2: the output layer predicts centimetres (networks.OUTPUT_UNIT_M)
MAX_WIDTH = 1 << 16  # hidden widths: the paper's are 512 and 1024
PICKLE_SUFFIXES = (".pt", ".pth", ".pkl", ".pickle", ".bin", ".ckpt")


def _default_loss_weights() -> dict[str, float]:
    from soma_cli.model.losses import LossWeights

    return LossWeights().to_dict()


@dataclass
class ModelConfig:
    """Everything needed to rebuild a SomaModel and to check it against its template and skeleton.

    n_features must be 9 (len(joint_names) - 1); canonical_digest is `canonical_digest` of the canonical
    arrays it was trained on; loss_weights are LossWeights.to_dict() after any ablation; `training`
    records hyper-parameters and results (not read back by the model)."""

    architecture: str
    n_features: int
    n_vertices: int
    joint_names: list[str]
    canonical_digest: str
    loss_weights: dict[str, float] = field(default_factory=lambda: _default_loss_weights())
    ablation: str = "none"
    widths: list[int] = field(default_factory=lambda: [512, 1024, 1024])
    dropout: float = 0.1
    training: dict = field(default_factory=dict)
    n_controls: int = 0  # control vertices of the output basis (0: one output per vertex)
    basis_nnz: int = 0  # stored entries of the output basis
    linear_path: bool = False  # mlp / unet: a linear map of the pose added to the output (networks.py)

    def to_dict(self) -> dict:
        return {"format": MODEL_FORMAT, "format_version": MODEL_FORMAT_VERSION, **asdict(self)}

    @classmethod
    def from_dict(cls, data, source: str = "config") -> "ModelConfig":
        """Validate a parsed config.json; raises InputError naming `source`."""
        from soma_cli.model.losses import ABLATIONS, LossWeights
        from soma_cli.model.networks import ARCHITECTURES

        if not isinstance(data, dict) or data.get("format") != MODEL_FORMAT:
            raise InputError(f"{source}: not a soma model config (no \"format\": \"{MODEL_FORMAT}\")")
        if data.get("format_version") != MODEL_FORMAT_VERSION:
            raise InputError(f"{source}: model format version {data.get('format_version')!r}, this soma reads "
                             f"{MODEL_FORMAT_VERSION}; retrain the model with this version")
        body = {k: v for k, v in data.items() if k not in ("format", "format_version")}
        known = set(cls.__dataclass_fields__)
        missing = sorted(k for k in ("architecture", "n_features", "n_vertices", "joint_names", "canonical_digest")
                         if k not in body)
        if missing:
            raise InputError(f"{source}: model config lacks {', '.join(missing)}")
        unknown = sorted(set(body) - known)
        if unknown:
            raise InputError(f"{source}: unknown model config field(s) {', '.join(unknown)}")
        config = cls(**body)
        problems = []
        if not isinstance(config.architecture, str) or config.architecture not in ARCHITECTURES:
            problems.append(f"architecture {_short(config.architecture)} is not one of {', '.join(ARCHITECTURES)}")
        if not (isinstance(config.joint_names, list) and all(isinstance(n, str) for n in config.joint_names)
                and len(config.joint_names) >= 2):
            problems.append("joint_names must be a list of at least 2 names")
        elif not _is_int(config.n_features) or config.n_features != 9 * (len(config.joint_names) - 1):
            problems.append(f"n_features {_short(config.n_features)} != 9 x ({len(config.joint_names)} joints - 1)")
        if not _is_int(config.n_vertices) or config.n_vertices < 3:
            problems.append(f"n_vertices must be an integer >= 3, got {_short(config.n_vertices)}")
        if not (isinstance(config.widths, list) and len(config.widths) == 3
                and all(_is_int(w) and 0 < w <= MAX_WIDTH for w in config.widths)):
            problems.append(f"widths must be 3 integers from 1 to {MAX_WIDTH}, got {_short(config.widths)}")
        if isinstance(config.dropout, bool) or not isinstance(config.dropout, (int, float)) \
                or not 0 <= config.dropout < 1:
            problems.append(f"dropout must be in [0, 1), got {_short(config.dropout)}")
        if not isinstance(config.ablation, str) or config.ablation not in ABLATIONS:
            problems.append(f"ablation {_short(config.ablation)} is not one of {', '.join(ABLATIONS)}")
        if not isinstance(config.canonical_digest, str) or len(config.canonical_digest) != 64:
            problems.append("canonical_digest must be a sha256 hex digest")
        if not (_is_int(config.n_controls) and _is_int(config.basis_nnz) and config.n_controls >= 0
                and config.basis_nnz >= 0 and (config.n_controls == 0) == (config.basis_nnz == 0)
                and _is_int(config.n_vertices) and config.n_controls <= config.n_vertices
                and config.basis_nnz <= config.n_controls * config.n_vertices):
            problems.append(f"n_controls {_short(config.n_controls)} and basis_nnz {_short(config.basis_nnz)} do "
                            "not describe an output basis of the template")
        if not isinstance(config.linear_path, bool):
            problems.append(f"linear_path must be true or false, got {_short(config.linear_path)}")
        if not isinstance(config.training, dict):
            problems.append(f"training must be an object (the training record), got {_short(config.training)}")
        if not isinstance(config.loss_weights, dict):
            problems.append("loss_weights must be an object of name: weight")
        else:
            bad = [name for name, value in config.loss_weights.items() if not _is_finite_number(value)]
            if bad:
                problems.append(f"loss weight {_short(bad[0])} must be a finite number >= 0, got "
                                f"{_short(config.loss_weights[bad[0]])}")
            else:
                try:
                    LossWeights.from_dict({name: float(value) for name, value in config.loss_weights.items()})
                except ValueError as err:
                    problems.append(str(err))
        if problems:
            raise InputError(f"{source}: {problems[0]}")
        return config


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_finite_number(value) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an integer too large for a float
        return False


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


TEMPLATE_DTYPES = {
    "skin": "float32", "muscle": "float32", "bone": "float32", "faces": "int32", "skin_weights": "float32",
    "joint_parents": "int32", "joint_offsets": "float32", "bind_transforms": "float32", "p_bind": "float32",
    "marker_face": "int32", "marker_bary": "float32", "marker_weights": "float32", "muscle_of": "int32",
    "marker_normal": "float32", "suit_markers": "int32", "atlas_corners": "float32", "marker_source": "uint8",
    "muscle_vertices": "float32", "muscle_faces": "int32", "muscle_vertex_offsets": "int64",
    "muscle_face_offsets": "int64", "muscle_bind_face": "int32", "muscle_bind_bary": "float32",
    "muscle_bind_offset": "float32",
}
"""The dtype of each array of the canonical template as a canonical store holds it (the canonical schema of
formats.store, which tests/test_learning.py checks this against): the digest is of the stored values."""


def canonical_digest(arrays: dict) -> str:
    """sha256 hex digest of canonical-store arrays: name -> array-like, hashed in name order as
    (name, dtype, shape, bytes). Arrays named in TEMPLATE_DTYPES are cast to that dtype first, so a
    template read as float64 hashes like the float32 store it came from."""
    digest = hashlib.sha256()
    for name in sorted(arrays):
        value = np.asarray(arrays[name])
        if name in TEMPLATE_DTYPES:
            value = value.astype(TEMPLATE_DTYPES[name], copy=False)
        value = np.ascontiguousarray(value)
        digest.update(f"{name}|{value.dtype.str}|{value.shape}|".encode())
        digest.update(value.tobytes())
    return digest.hexdigest()


def check_canonical(config: ModelConfig, arrays: dict, source: str = "canonical store") -> None:
    """Raise InputError unless `arrays` are the template the model was trained on."""
    n_vertices = int(np.asarray(arrays["skin"]).shape[0]) if "skin" in arrays else None
    if n_vertices is not None and n_vertices != config.n_vertices:
        raise InputError(f"{source}: the template has {n_vertices} vertices, the model {config.n_vertices}; use the "
                         "template the model was trained on or retrain the model")
    found = canonical_digest(arrays)
    if found != config.canonical_digest:
        raise InputError(f"{source}: this canonical template (digest {found[:12]}) is not the one the model was "
                         f"trained on ({config.canonical_digest[:12]}); use that template or retrain the model")


def build_model(config: ModelConfig, seed: int | None = None):
    """A fresh SomaModel for `config`; with `seed`, its initial weights depend only on the seed."""
    import torch

    from soma_cli.model.networks import SomaModel

    if seed is not None:
        torch.manual_seed(int(seed))
    return SomaModel(config.n_features, config.n_vertices, config.architecture, tuple(config.widths),
                     float(config.dropout), int(config.n_controls), int(config.basis_nnz),
                     bool(config.linear_path))


# ---------------------------------------------------------------------------------------------------------
# small file helpers (atomic replace, JSON, safetensors)

WEIGHTS_DIGEST_KEY = "weights_sha256"  # in config.json, beside the ModelConfig's fields
CHECKPOINT_DIGESTS_KEY = "sha256"  # in a checkpoint's state.json: file name -> digest


def _write_atomic(path: Path, data: bytes) -> None:
    """`data` to a temporary beside `path`, then renamed over it. Plain open(): the file's mode follows the
    umask (safetensors' own writer creates 0600 files, unreadable to the other users of a shared model).
    A write the file system refuses (full disk, no permission) is the user's to fix: errors.write_error."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as stream:
            stream.write(data)
        os.replace(tmp, path)
    except OSError as error:
        # on a read-only file system the unlink fails too (EROFS): that must not replace the error reported
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        raise write_error(path, error) from None


def _write_json(path: Path, data) -> None:
    _write_atomic(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as err:  # ValueError: bad UTF-8 or JSON, 4300+ digit integers
        raise read_error(path, err, f"a model's {path.name}", "JSON") from None


def _save_tensors(path: Path, tensors: dict) -> str:
    """Write `tensors` as safetensors -> the sha256 hex digest of the file written."""
    from safetensors.torch import save

    clean = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    data = save(clean)
    _write_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def _read_digests(value, source: Path, names) -> dict[str, str] | None:
    """A recorded {file: sha256} (or one digest for names[0]) after checking its form; None when absent."""
    if value is None:
        return None
    if isinstance(value, str):
        value = {names[0]: value}
    if not (isinstance(value, dict) and all(isinstance(value.get(n), str) and len(value[n]) == 64
                                            and all(c in "0123456789abcdef" for c in value[n]) for n in names)):
        raise InputError(f"{source}: the recorded sha256 of {' and '.join(names)} is not a sha256 hex digest; "
                         "restore the file or retrain the model")
    return {n: value[n] for n in names}


def _check_digest(path: Path, data: bytes, expected: str | None, recorded_in: Path) -> None:
    if expected is None:
        return
    found = hashlib.sha256(data).hexdigest()
    if found != expected:
        raise InputError(f"{path}: its sha256 ({found[:12]}) is not the one {recorded_in.name} records "
                         f"({expected[:12]}): the file is damaged or was replaced; restore it or retrain the model")


_BYTES = object()  # key under which _load_tensors(keep_bytes=True) leaves the file's bytes


def _load_tensors(path: Path, expected_sha256: str | None = None, recorded_in: Path | None = None,
                  keep_bytes: bool = False) -> dict:
    """safetensors file -> {name: cpu tensor}; anything else (a pickle, a truncated file) -> InputError.
    With `expected_sha256`, bytes that are not the recorded ones are refused too (after the tensors parse, so a
    file that is not safetensors at all is called that)."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    if not path.is_file():
        folder = path.parent
        pickles = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in PICKLE_SUFFIXES) \
            if folder.is_dir() else []
        hint = (f"; {folder} holds {', '.join(pickles)}, a pickle-based format that soma never loads "
                "(it can run code)") if pickles else ""
        raise InputError(f"{path}: missing{hint}")
    try:
        data = path.read_bytes()
        tensors = load(data)
    except (SafetensorError, OSError, ValueError, RuntimeError) as err:
        first = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise InputError(f"{path}: not a readable safetensors file ({first}); soma loads weights only from "
                         "safetensors and never unpickles") from None
    _check_digest(path, data, expected_sha256, recorded_in or path.parent / CONFIG_FILE)
    if keep_bytes:
        tensors[_BYTES] = data
    return tensors


def _load_state_dict(module, tensors: dict, path: Path) -> None:
    """Load `tensors` into `module` after checking names, shapes and dtypes exactly (InputError otherwise)."""
    _check_tensors(module, tensors, path)
    module.load_state_dict(tensors, strict=True)


def _check_tensors(module, tensors: dict, path: Path) -> None:
    """InputError unless `tensors` has exactly the names, shapes and dtypes of `module`'s state dict."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing or extra:
        what = f"lacks {missing[0]}" if missing else f"has unexpected tensor {extra[0]}"
        raise InputError(f"{path}: {what} ({len(missing)} missing, {len(extra)} unexpected); the weights do not "
                         "belong to this model config")
    for name, want in expected.items():
        got = tensors[name]
        if tuple(got.shape) != tuple(want.shape) or got.dtype != want.dtype:
            raise InputError(f"{path}: tensor {name} is {tuple(got.shape)} {got.dtype}, the config needs "
                             f"{tuple(want.shape)} {want.dtype}")


# ---------------------------------------------------------------------------------------------------------
# the model folder


def save_model(directory, model, config: ModelConfig) -> Path:
    """Write config.json and weights.safetensors into `directory` (created if needed); returns it."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    digest = _save_tensors(directory / WEIGHTS_FILE, model.state_dict())
    _write_json(directory / CONFIG_FILE, {**config.to_dict(), WEIGHTS_DIGEST_KEY: digest})
    return directory


def _read_config(directory) -> tuple[ModelConfig, str | None]:
    """(config, the recorded sha256 of the weights or None for a folder written before soma recorded it)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: no such model folder")
    path = directory / CONFIG_FILE
    data = _read_json(path)
    digest = None
    if isinstance(data, dict) and WEIGHTS_DIGEST_KEY in data:
        data = dict(data)
        digests = _read_digests(data.pop(WEIGHTS_DIGEST_KEY), path, [WEIGHTS_FILE])
        digest = digests[WEIGHTS_FILE]
    return ModelConfig.from_dict(data, str(path)), digest


def load_config(directory) -> ModelConfig:
    return _read_config(directory)[0]


def load_model(directory, device="cpu"):
    """Read a model folder -> (SomaModel in eval mode on `device`, ModelConfig). Raises InputError on any
    problem: missing or invalid config, weights that are not safetensors, tensors that do not fit, or weights
    whose sha256 is not the one config.json records."""
    import torch

    from soma_cli.runtime import log

    directory = Path(directory)
    config, digest = _read_config(directory)
    path = directory / WEIGHTS_FILE
    if digest is None:
        log.warn(f"{directory / CONFIG_FILE}: records no sha256 of {WEIGHTS_FILE} (written by an older soma), so "
                 "the weights cannot be checked; retrain or re-save the model to record it")
    tensors = _load_tensors(path, keep_bytes=True)
    data = tensors.pop(_BYTES)
    # The tensors are checked against a model without storage first: a config that asks for a huge network
    # next to small weights is refused before anything of its size is allocated. The digest after the shapes:
    # weights of another model are then called that, not merely "damaged".
    with torch.device("meta"):
        shapes_only = build_model(config)
    _check_tensors(shapes_only, tensors, path)
    _check_digest(path, data, digest, directory / CONFIG_FILE)
    del data
    model = build_model(config)
    _load_state_dict(model, tensors, path)
    return model.to(device).eval(), config


# ---------------------------------------------------------------------------------------------------------
# training checkpoints


def save_training_checkpoint(directory, model, optimizer, state: dict) -> Path:
    """Write a checkpoint folder (model, Adam state flattened to safetensors + JSON, `state` JSON)."""
    import torch

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    optimizer_state = optimizer.state_dict()
    tensors, other = {}, {}
    for index, entries in optimizer_state["state"].items():
        for key, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{index}.{key}"] = value
            else:
                other.setdefault(str(index), {})[key] = value
    digests = {WEIGHTS_FILE: _save_tensors(directory / WEIGHTS_FILE, model.state_dict()),
               OPTIMIZER_TENSORS_FILE: _save_tensors(directory / OPTIMIZER_TENSORS_FILE, tensors)}
    _write_json(directory / OPTIMIZER_JSON_FILE, {"param_groups": optimizer_state["param_groups"],
                                                  "state_values": other})
    # last: its presence marks the checkpoint complete
    _write_json(directory / STATE_FILE, {**state, CHECKPOINT_DIGESTS_KEY: digests})
    return directory


def read_training_state(directory) -> dict:
    """The state.json of a checkpoint folder (epoch, history, hyper-parameters, config)."""
    state = _read_json(Path(directory) / STATE_FILE)
    if not isinstance(state, dict) or not isinstance(state.get("epoch"), int) or \
            not isinstance(state.get("history"), list):
        raise InputError(f"{Path(directory) / STATE_FILE}: not a soma training state (needs epoch and history)")
    return state


def load_training_checkpoint(directory, model, optimizer) -> dict:
    """Restore model and optimizer from a checkpoint folder in place; returns its state.json contents."""
    directory = Path(directory)
    state = read_training_state(directory)
    recorded = _read_digests(state.get(CHECKPOINT_DIGESTS_KEY), directory / STATE_FILE,
                             [WEIGHTS_FILE, OPTIMIZER_TENSORS_FILE]) or {}
    _load_state_dict(model, _load_tensors(directory / WEIGHTS_FILE, recorded.get(WEIGHTS_FILE),
                                          directory / STATE_FILE), directory / WEIGHTS_FILE)
    tensors = _load_tensors(directory / OPTIMIZER_TENSORS_FILE, recorded.get(OPTIMIZER_TENSORS_FILE),
                            directory / STATE_FILE)
    meta = _read_json(directory / OPTIMIZER_JSON_FILE)
    path = directory / OPTIMIZER_TENSORS_FILE
    params = [p for group in optimizer.param_groups for p in group["params"]]
    entries: dict[int, dict] = {}
    for name, value in tensors.items():
        parts = name.split(".")
        if len(parts) != 3 or parts[0] != "state" or not parts[1].isdigit() or int(parts[1]) >= len(params):
            raise InputError(f"{path}: unexpected tensor {name}")
        index, key = int(parts[1]), parts[2]
        if key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq") and tuple(value.shape) != tuple(params[index].shape):
            raise InputError(f"{path}: {name} is {tuple(value.shape)}, parameter {index} is "
                             f"{tuple(params[index].shape)}")
        entries.setdefault(index, {})[key] = value
    for index, values in (meta.get("state_values") or {}).items():
        entries.setdefault(int(index), {}).update(values)
    groups = meta.get("param_groups")
    if not isinstance(groups, list) or len(groups) != len(optimizer.param_groups):
        raise InputError(f"{directory / OPTIMIZER_JSON_FILE}: param groups do not match the optimizer")
    for group in groups:
        if "betas" in group:
            group["betas"] = tuple(group["betas"])
    try:
        optimizer.load_state_dict({"state": entries, "param_groups": groups})
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(f"{directory}: optimizer state does not fit: {err}") from None
    return state
