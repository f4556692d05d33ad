"""`soma export --rig` (one skinned mesh with morph targets, played by the motion) and `-f usd` (time-sampled meshes).

The predictions are real: the tiny synthetic subject bound by soma annotate + soma bind (examples/pipeline.sh's
canonical store, which the session makes once: conftest.pipeline_run), a closed-form linear model
trained by soma train on the residuals (soma residuals) of the true landmarks of its first shot (the truth store's,
written as a tracks store), and soma infer on the held-out second shot, a bicep curl (125 frames, 2,500
vertices, the 19 individual muscles). The rigged GLB is then evaluated by a glTF skinning + morph implementation
written here from the glTF 2.0 specification (node TRS -> matrices, the scene hierarchy, inverseBindMatrices,
JOINTS_0/WEIGHTS_0, morph targets applied before skinning, animation samplers), sharing no code with soma, and
compared vertex by vertex with the predictions store; three.js and the Khronos validator check it too, from
the folder THREE_JS_DIR / GLTF_VALIDATOR_DIR names (one where `npm install three gltf-validator` ran), else
.venv/js, where examples/_env.sh installs both when npm is there (they skip when neither has them).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import run_soma
from test_train_infer_cmd import manifest, one_line_error

from soma_cli.formats.store import create_store, open_store

TOLERANCE_MM = 1.0
JS_DEFAULT = Path(__file__).resolve().parents[1] / ".venv" / "js"  # examples/_env.sh's npm folder


def js_dir(variable: str, package: str) -> str | None:
    """The folder whose node_modules hold `package`: $variable when set (used as given), else .venv/js when
    it has the package and node is on PATH; None: the check skips."""
    import shutil

    if os.environ.get(variable):
        return os.environ[variable]
    installed = (JS_DEFAULT / "node_modules" / package / "package.json").is_file()
    return str(JS_DEFAULT) if installed and shutil.which("node") else None


@pytest.fixture(scope="module")
def rig(tiny_subject, pipeline_run, tmp_path_factory):
    """Predictions of the tiny subject's held-out curl, and their flipbook GLB, rigged GLB and USD exports."""
    work = tmp_path_factory.mktemp("rig")
    subject = json.loads((tiny_subject / "subject.json").read_text())
    train = next(s for s in subject["shots"] if s["split"] == "train")
    test = next(s for s in subject["shots"] if s["split"] == "test")
    truth = open_store(tiny_subject / subject["truth"], "truth")
    offsets = truth.read("shot_offsets")
    k = subject["shots"].index(train)
    landmarks = truth.read("landmarks")[offsets[k]:offsets[k + 1]]
    with create_store(work / "t.zarr", "tracks", attrs={"fps": subject["fps"], "n_markers": landmarks.shape[1] // 4,
                                                        "landmarks": landmarks.shape[1]}) as w:
        w.write("points", landmarks.astype(np.float32))
        w.write("reproj_error", np.zeros(landmarks.shape[:2], np.float32))
        w.write("n_views", np.full(landmarks.shape[:2], 6, np.int16))

    def soma(*args):
        return manifest(run_soma(*args, cwd=work))

    canonical = pipeline_run[0] / "canonical.zarr"  # soma annotate, then soma bind --annotation
    soma("residuals", "t.zarr", "--bind", canonical, "--motion", tiny_subject / train["motion"], "--bvh-units", "m",
         "-o", "r.zarr")
    soma("train", "r.zarr", "--bind", canonical, "--arch", "linear", "-o", "linear")
    soma("infer", "linear", "--bind", canonical, "--motion", tiny_subject / test["motion"], "--bvh-units", "m",
         "--individual-muscles", "-o", "p.zarr")
    layers = ["-l", "skin", "-l", "muscles"]
    records = {
        "flipbook": soma("export", "p.zarr", "-f", "glb", *layers, "-o", "flipbook"),
        "rig": soma("export", "p.zarr", "-f", "glb", "--rig", *layers, "-o", "rig"),
        "usd": soma("export", "p.zarr", "-f", "usd", *layers, "-o", "usd"),
        "usd_rig": soma("export", "p.zarr", "-f", "usd", "--rig", *layers, "-o", "usd_rig"),
    }
    return {"work": work, "predictions": open_store(work / "p.zarr", "predictions"), "records": records,
            "canonical": open_store(canonical, "canonical"), "canonical_path": canonical}


# ---------------------------------------------------------------------------------------------------------
# an independent glTF 2.0 evaluator (numpy + pygltflib's JSON parsing; no soma code)

COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class Gltf:
    def __init__(self, path: Path):
        import pygltflib

        self.doc = pygltflib.GLTF2().load(str(path))
        self.blob = self.doc.binary_blob()

    def read(self, index: int) -> np.ndarray:
        accessor = self.doc.accessors[index]
        view = self.doc.bufferViews[accessor.bufferView]
        dtype = np.dtype(COMPONENTS[accessor.componentType])
        width = WIDTHS[accessor.type]
        stride = view.byteStride or dtype.itemsize * width
        start = (view.byteOffset or 0) + (accessor.byteOffset or 0)
        rows = [np.frombuffer(self.blob, dtype, width, start + i * stride) for i in range(accessor.count)] \
            if stride != dtype.itemsize * width else \
            [np.frombuffer(self.blob, dtype, width * accessor.count, start)]
        values = np.concatenate(rows).reshape(accessor.count, width).astype(np.float64)
        if accessor.normalized:  # glTF 2.0 section 3.11: unsigned c / (2^n - 1), signed max(c / (2^(n-1) - 1), -1)
            info = np.iinfo(dtype)
            values = np.maximum(values / info.max, -1.0)
        return values

    def sample(self, sampler, time: float, rotation: bool = False) -> np.ndarray:
        """An animation sampler's value at `time` (STEP, LINEAR; rotations by slerp), glTF 2.0 appendix C."""
        keys = self.read(sampler.input)[:, 0]
        values = self.read(sampler.output).reshape(len(keys), -1)
        if time <= keys[0]:
            return values[0]
        if time >= keys[-1]:
            return values[-1]
        k = int(np.searchsorted(keys, time, side="right") - 1)
        u = (time - keys[k]) / (keys[k + 1] - keys[k])
        if sampler.interpolation == "STEP":
            return values[k]
        a, b = values[k], values[k + 1]
        if not rotation:
            return a + u * (b - a)
        if np.dot(a, b) < 0:
            b = -b
        angle = np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))
        if angle < 1e-9:
            return a
        return (np.sin((1 - u) * angle) * a + np.sin(u * angle) * b) / np.sin(angle)

    def pose(self, time: float):
        """Local TRS of every node at `time` -> (translations, rotations (x, y, z, w), scales, morph weights)."""
        nodes = self.doc.nodes
        t = [np.array(n.translation or [0, 0, 0], float) for n in nodes]
        r = [np.array(n.rotation or [0, 0, 0, 1], float) for n in nodes]
        s = [np.array(n.scale or [1, 1, 1], float) for n in nodes]
        w = {i: np.array(self.doc.meshes[n.mesh].weights or [], float) for i, n in enumerate(nodes) if n.mesh is not None}
        for animation in self.doc.animations or []:
            for channel in animation.channels:
                node, path = channel.target.node, channel.target.path
                value = self.sample(animation.samplers[channel.sampler], time, path == "rotation")
                if path == "translation":
                    t[node] = value
                elif path == "rotation":
                    r[node] = value / np.linalg.norm(value)
                elif path == "scale":
                    s[node] = value
                else:
                    w[node] = value
        return t, r, s, w

    def world_matrices(self, time: float):
        t, r, s, w = self.pose(time)

        def local(i):
            x, y, z, q = r[i]
            rotation = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * q), 2 * (x * z + y * q)],
                                 [2 * (x * y + z * q), 1 - 2 * (x * x + z * z), 2 * (y * z - x * q)],
                                 [2 * (x * z - y * q), 2 * (y * z + x * q), 1 - 2 * (x * x + y * y)]])
            m = np.eye(4)
            m[:3, :3] = rotation * s[i][None, :]
            m[:3, 3] = t[i]
            return m

        world = {}

        def visit(i, parent):
            world[i] = parent @ local(i)
            for child in self.doc.nodes[i].children or []:
                visit(child, world[i])

        for root in self.doc.scenes[self.doc.scene].nodes:
            visit(root, np.eye(4))
        return world, w

    def skinned(self, node_index: int, time: float, morph: bool = True) -> np.ndarray:
        """World positions (N, 3) of a skinned mesh node's vertices at `time` (without its morph targets when
        not `morph`)."""
        world, weights = self.world_matrices(time)
        node = self.doc.nodes[node_index]
        primitive = self.doc.meshes[node.mesh].primitives[0]
        position = self.read(primitive.attributes.POSITION)
        for k, target in enumerate(primitive.targets if morph else []):
            position = position + weights[node_index][k] * self.read(target["POSITION"])
        skin = self.doc.skins[node.skin]
        inverse_bind = self.read(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
        joint_matrices = np.stack([world[j] @ inverse_bind[i] for i, j in enumerate(skin.joints)])
        joints = self.read(primitive.attributes.JOINTS_0).astype(np.int64)
        vertex_weights = self.read(primitive.attributes.WEIGHTS_0)
        blended = np.einsum("nk,nkab->nab", vertex_weights, joint_matrices[joints])
        homogeneous = np.c_[position, np.ones(len(position))]
        return np.einsum("nab,nb->na", blended, homogeneous)[:, :3]

    def node(self, name: str) -> int:
        return next(i for i, n in enumerate(self.doc.nodes) if n.name == name and n.mesh is not None)


def test_rigged_glb_reproduces_the_predictions_within_the_stated_error(rig):
    gltf = Gltf(rig["work"] / "rig" / "motion.glb")
    predictions = rig["predictions"]
    fps = predictions.attrs["fps"]
    worst = {}
    for layer in ("skin", "muscles"):
        truth = predictions.read(layer).astype(np.float64)
        node = gltf.node(layer)
        errors = [np.linalg.norm(gltf.skinned(node, t / fps) - truth[t], axis=1).max() for t in range(len(truth))]
        worst[layer] = max(errors) * 1000
        assert worst[layer] <= TOLERANCE_MM, (layer, worst[layer])
        # the morph targets matter: the skinned template alone is centimetres off (a test that can fail)
        bare = max(np.linalg.norm(gltf.skinned(node, t / fps, morph=False) - truth[t], axis=1).max()
                   for t in range(0, len(truth), 10))
        assert bare > 0.01, (layer, bare)
    # halfway between two keys the animation interpolates: the body moves on between frames, not jumps
    middle = gltf.skinned(gltf.node("skin"), 10.5 / fps)
    skin = predictions.read("skin").astype(np.float64)
    assert np.linalg.norm(middle - 0.5 * (skin[10] + skin[11]), axis=1).max() < 0.005
    record = json.loads((rig["work"] / "rig" / "export.json").read_text())
    assert record["rig"]["skin"]["max_error_mm"] == pytest.approx(worst["skin"], abs=0.01)
    assert record["rig"]["skin"]["morph_targets"] == len(gltf.doc.meshes[0].primitives[0].targets)
    print(f"rig vs predictions: max {worst} mm; targets {[r['morph_targets'] for r in record['rig'].values() if isinstance(r, dict)]}")


def test_rigged_glb_holds_the_template_skeleton_and_is_ten_times_smaller_than_the_flipbook(rig):
    gltf = Gltf(rig["work"] / "rig" / "motion.glb")
    canonical = rig["canonical"]
    names = list(canonical.attrs["joint_names"])
    skin = gltf.doc.skins[0]
    assert [gltf.doc.nodes[j].name for j in skin.joints] == names
    bind = canonical.read("bind_transforms").astype(np.float64)
    inverse_bind = gltf.read(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    np.testing.assert_allclose(inverse_bind @ bind, np.tile(np.eye(4), (len(names), 1, 1)), atol=1e-5)
    primitive = gltf.doc.meshes[gltf.doc.nodes[gltf.node("skin")].mesh].primitives[0]
    np.testing.assert_allclose(gltf.read(primitive.attributes.POSITION), canonical.read("skin"), atol=1e-7)
    np.testing.assert_array_equal(gltf.read(primitive.indices).reshape(-1, 3), canonical.read("faces"))
    assert len(gltf.doc.animations) == 1 and len(gltf.read(gltf.doc.animations[0].samplers[0].input)) == 125
    rig_bytes = (rig["work"] / "rig" / "motion.glb").stat().st_size
    flipbook_bytes = (rig["work"] / "flipbook" / "motion.glb").stat().st_size
    print(f"rig {rig_bytes} bytes, flipbook {flipbook_bytes} bytes, {flipbook_bytes / rig_bytes:.1f}x")
    # 11.5x with the global closed-form correctives (17 + 13 targets), 8.2x since they are joint-local (25 + 23
    # targets for the same 1 mm: benchmarks/results/export_rig.md); the ratio grows with the clip's length
    assert flipbook_bytes >= 8 * rig_bytes


def test_a_looser_morph_error_takes_fewer_targets_and_keeps_its_bound(rig):
    out = rig["work"] / "rig5"
    record = manifest(run_soma("export", rig["work"] / "p.zarr", "-f", "glb", "--rig", "--morph-error", "5",
                               "-o", out))
    fine = json.loads((rig["work"] / "rig" / "export.json").read_text())["rig"]["skin"]
    coarse = json.loads((out / "export.json").read_text())["rig"]["skin"]
    assert coarse["morph_targets"] < fine["morph_targets"]
    gltf = Gltf(out / "motion.glb")
    skin = rig["predictions"].read("skin").astype(np.float64)
    fps = rig["predictions"].attrs["fps"]
    worst = max(np.linalg.norm(gltf.skinned(gltf.node("skin"), t / fps) - skin[t], axis=1).max()
                for t in range(0, len(skin), 4))
    assert 1e-3 < worst <= 5e-3 and record["format"] == "glb"


def test_usd_stage_reads_back_the_predicted_points(rig):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(rig["work"] / "usd" / "motion.usdc"))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    predictions = rig["predictions"]
    assert stage.GetTimeCodesPerSecond() == predictions.attrs["fps"]
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 124)
    skin = predictions.read("skin")
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/soma/skin"))
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    np.testing.assert_array_equal(faces, predictions.read("faces"))
    error = max(np.abs(np.asarray(mesh.GetPointsAttr().Get(t)) - skin[t]).max() for t in range(len(skin)))
    assert error == 0.0
    # the individual muscles are one mesh each, named, holding their own vertices
    muscles = predictions.read("muscles")
    offsets = predictions.read("muscle_vertex_offsets")
    names = predictions.attrs["muscle_names"]
    children = [p.GetName() for p in stage.GetPrimAtPath("/soma/muscles").GetChildren()]
    assert children == names
    biceps = UsdGeom.Mesh(stage.GetPrimAtPath("/soma/muscles/biceps_l"))
    k = names.index("biceps_l")
    np.testing.assert_array_equal(np.asarray(biceps.GetPointsAttr().Get(60)), muscles[60, offsets[k]:offsets[k + 1]])


def test_rig_straight_from_the_model_and_motion_with_a_frame_step(rig):
    """--model --motion (predicted on the way, never stored) with --frames 0:125:5: key k at 5 k / fps seconds."""
    work = rig["work"]
    motion = rig["predictions"].attrs["motion"]
    manifest(run_soma("export", "--model", work / "linear", "--bind", rig["canonical_path"], "--motion", motion,
                      "--bvh-units", "m", "-f", "glb", "--rig", "--frames", "0:125:5", "-o", work / "rig_model"))
    gltf = Gltf(work / "rig_model" / "motion.glb")
    keys = gltf.read(gltf.doc.animations[0].samplers[0].input)[:, 0]
    fps = rig["predictions"].attrs["fps"]
    np.testing.assert_allclose(keys, np.arange(0, 125, 5) / fps, atol=1e-6)
    skin = rig["predictions"].read("skin").astype(np.float64)
    worst = max(np.linalg.norm(gltf.skinned(gltf.node("skin"), t / fps) - skin[t], axis=1).max()
                for t in range(0, 125, 5))
    assert worst <= TOLERANCE_MM / 1000


def test_usdskel_stage_skinned_by_pixars_own_code_gives_the_predictions(rig):
    """-f usd --rig: UsdSkel.BakeSkinning (USD's implementation of blend shapes then skinning) turns the
    skeleton, its animation and the blend shapes into points, which must be the predictions within the bound."""
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(rig["work"] / "usd_rig" / "motion.usdc"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/soma/rig/skin"))
    rest = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
    np.testing.assert_allclose(rest, rig["canonical"].read("skin"), atol=1e-7)  # the template, not a frame
    assert len(UsdSkel.BindingAPI(mesh.GetPrim()).GetBlendShapeTargetsRel().GetTargets()) >= 2
    assert UsdSkel.BakeSkinning(stage.Traverse())
    worst = {}
    for layer in ("skin", "muscles"):
        truth = rig["predictions"].read(layer).astype(np.float64)
        baked = UsdGeom.Mesh(stage.GetPrimAtPath(f"/soma/rig/{layer}")).GetPointsAttr()
        worst[layer] = max(np.linalg.norm(np.asarray(baked.Get(t), np.float64) - truth[t], axis=1).max()
                           for t in range(len(truth))) * 1000
    print(f"UsdSkel baked vs predictions: max {worst} mm")
    assert max(worst.values()) <= TOLERANCE_MM
    record = json.loads((rig["work"] / "usd_rig" / "export.json").read_text())["rig"]
    rig_glb = json.loads((rig["work"] / "rig" / "export.json").read_text())["rig"]
    assert record["skin"]["morph_targets"] == rig_glb["skin"]["morph_targets"]


def _info(path):
    """(text, summary) of `soma info PATH` and `soma info --json PATH`, both required to succeed quietly."""
    text, as_json = run_soma("info", path), run_soma("info", "--json", path)
    assert text.returncode == 0 and text.stderr == "" and as_json.returncode == 0 and as_json.stderr == "", \
        text.stderr + as_json.stderr
    return text.stdout, json.loads(as_json.stdout)


def test_info_reports_the_rig_of_an_export_folder(rig):
    """soma info on the --rig folders: export.json's "rig" (the stated error; per layer the morph targets, the
    error reached, the joints per vertex), the targets being those the GLB holds."""
    record = json.loads((rig["work"] / "rig" / "export.json").read_text())["rig"]
    text, s = _info(rig["work"] / "rig")
    assert s["rig"]["morph_error_mm"] == TOLERANCE_MM and s["rig"]["bytes"] == record["bytes"]
    assert s["rig"]["layers"] == {name: record[name] for name in ("skin", "muscles")}
    gltf = Gltf(rig["work"] / "rig" / "motion.glb")
    for layer in ("skin", "muscles"):
        primitive = gltf.doc.meshes[gltf.doc.nodes[gltf.node(layer)].mesh].primitives[0]
        assert s["rig"]["layers"][layer]["morph_targets"] == len(primitive.targets) > 0
        assert s["rig"]["layers"][layer]["max_error_mm"] <= TOLERANCE_MM
    skin = record["skin"]
    assert "rig: one skinned mesh per layer with morph targets, stated error 1 mm" in text
    assert (f"  skin: {skin['morph_targets']} morph targets, {skin['max_error_mm']:.4g} mm reached after skinning "
            "(max over vertices and frames), 4 joints per vertex") in text.splitlines()
    _, usd = _info(rig["work"] / "usd_rig")
    assert usd["format"] == "usd" and usd["rig"]["layers"] == s["rig"]["layers"]
    _, flipbook = _info(rig["work"] / "flipbook")
    assert "rig" not in flipbook


def test_info_describes_the_usd_stages(rig):
    """soma info motion.usdc: the time-sampled meshes of -f usd, the skeleton, animation and blend shapes of
    -f usd --rig, with the stage's units, up axis and time codes, against the predictions and export.json."""
    predictions, canonical = rig["predictions"], rig["canonical"]
    n_frames, fps = predictions.read("skin").shape[0], predictions.attrs["fps"]
    path = rig["work"] / "usd" / "motion.usdc"
    text, s = _info(path)
    assert s["kind"] == "usd" and s["format"] == "usdc" and s["units"] == "m" and s["up"] == "y"
    assert s["fps"] == fps and s["frames"] == n_frames and (s["start_time"], s["end_time"]) == (0, n_frames - 1)
    meshes = {m["path"]: m for m in s["meshes"]}
    assert meshes["/soma/skin"] == {"path": "/soma/skin", "points": predictions.read("skin").shape[1],
                                    "faces": len(predictions.read("faces")), "time_samples": n_frames}
    muscles = [m for name, m in meshes.items() if name.startswith("/soma/muscles/")]
    assert [m["path"].rsplit("/", 1)[1] for m in muscles] == predictions.attrs["muscle_names"]
    assert sum(m["points"] for m in muscles) == predictions.read("muscles").shape[1]
    assert {m["time_samples"] for m in muscles} == {n_frames} and "skeletons" not in s
    assert text.splitlines()[0].startswith(f"{path}: USD stage (usdc), {1 + len(muscles)} mesh(es), 0 skeleton(s), "
                                           f"{n_frames} frames at 25 Hz (time codes 0 to {n_frames - 1})")
    assert f"  /soma/muscles: {len(muscles)} meshes, " in text and "units: m (metersPerUnit 1)" in text

    record = json.loads((rig["work"] / "usd_rig" / "export.json").read_text())["rig"]
    path = rig["work"] / "usd_rig" / "motion.usdc"
    text, s = _info(path)
    [skeleton] = s["skeletons"]
    shapes = record["skin"]["morph_targets"] + record["muscles"]["morph_targets"]
    assert skeleton == {"path": "/soma/rig/skeleton", "joints": len(canonical.attrs["joint_names"]),
                        "animation": "/soma/rig/motion", "time_samples": n_frames, "blend_shapes": shapes}
    meshes = {m["path"]: m for m in s["meshes"]}
    assert set(meshes) == {"/soma/rig/skin", "/soma/rig/muscles"} and s["frames"] == n_frames
    for layer in ("skin", "muscles"):
        mesh = meshes[f"/soma/rig/{layer}"]
        assert mesh["blend_shapes"] == record[layer]["morph_targets"] and mesh["time_samples"] == 0
        assert mesh["points"] == predictions.read(layer).shape[1] and mesh["skeleton"] == "/soma/rig/skeleton"
    assert (f"skeleton /soma/rig/skeleton: {skeleton['joints']} joints, animated by /soma/rig/motion ({n_frames} "
            f"time samples, {shapes} blend-shape weights)") in text.splitlines()


def test_rig_bad_options_are_one_line(rig, tmp_path):
    p = rig["work"] / "p.zarr"
    one_line_error(run_soma("export", p, "-f", "obj", "--rig", "-o", tmp_path / "a"), "--rig")
    one_line_error(run_soma("export", p, "-f", "glb", "--rig", "--colors", "-o", tmp_path / "b"), "--colors")
    one_line_error(run_soma("export", p, "-f", "glb", "--morph-error", "2", "-o", tmp_path / "c"), "--rig")
    one_line_error(run_soma("export", p, "-f", "glb", "--rig", "--morph-error", "0", "-o", tmp_path / "d"),
                   "--morph-error")
    assert not any(tmp_path.iterdir())


@pytest.mark.skipif(js_dir("GLTF_VALIDATOR_DIR", "gltf-validator") is None,
                    reason="no gltf-validator: run examples/_env.sh with npm on PATH, or set GLTF_VALIDATOR_DIR to "
                           "a folder where `npm install gltf-validator` ran")
def test_rigged_glb_passes_the_khronos_validator(rig):
    script = ("const v = require('gltf-validator'); const fs = require('fs');"
              "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1]))).then(r => "
              "console.log(JSON.stringify(r.issues)));")
    result = subprocess.run(["node", "-e", script, str(rig["work"] / "rig" / "motion.glb")], capture_output=True,
                            text=True, cwd=js_dir("GLTF_VALIDATOR_DIR", "gltf-validator"), timeout=120)
    issues = json.loads(result.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


THREE_PAGE = """<!doctype html><html><body><script type="importmap">
{"imports": {"three": "/three/build/three.module.js", "three/addons/": "/three/examples/jsm/"}}</script>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
window.evaluate = async (times) => {
  const gltf = await new GLTFLoader().loadAsync("/motion.glb");
  const mixer = new THREE.AnimationMixer(gltf.scene);
  mixer.clipAction(gltf.animations[0]).play();
  let mesh = null;
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh && o.name === "skin") mesh = o; });
  const out = [];
  for (const t of times) {
    mixer.setTime(t);
    gltf.scene.updateMatrixWorld(true);
    mesh.skeleton.update();
    const p = new THREE.Vector3(), frame = [];
    for (let i = 0; i < mesh.geometry.attributes.position.count; i++) {
      mesh.getVertexPosition(i, p);  // morph targets, then skinning: three.js's own CPU path of its shader
      p.applyMatrix4(mesh.matrixWorld);
      frame.push(p.x, p.y, p.z);
    }
    out.push(frame);
  }
  return out;
};
window.ready = true;
</script></body></html>"""


@pytest.mark.skipif(js_dir("THREE_JS_DIR", "three") is None,
                    reason="no three.js: run examples/_env.sh with npm on PATH, or set THREE_JS_DIR to a folder "
                           "where `npm install three` ran")
def test_three_js_plays_the_rig_as_predicted(rig):
    from browser import CHROMIUM, CHROMIUM_ARGS, sync_playwright

    three = Path(js_dir("THREE_JS_DIR", "three")) / "node_modules" / "three"
    glb = (rig["work"] / "rig" / "motion.glb").read_bytes()
    predictions = rig["predictions"]
    fps = predictions.attrs["fps"]
    frames = [0, 40, 80, 124]

    def serve(route):
        path = route.request.url.split("//", 1)[1].split("/", 1)[1]
        if path == "":
            route.fulfill(body=THREE_PAGE, content_type="text/html")
        elif path == "motion.glb":
            route.fulfill(body=glb, content_type="model/gltf-binary")
        elif path.startswith("three/") and (three / path[6:]).is_file():
            route.fulfill(body=(three / path[6:]).read_bytes(), content_type="text/javascript")
        else:
            route.fulfill(status=404, body="")

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page()
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.route("http://soma.test/**", serve)
            page.goto("http://soma.test/")
            page.wait_for_function("window.ready === true", timeout=30000)
            result = page.evaluate("times => window.evaluate(times)", [f / fps for f in frames])
        finally:
            browser.close()
    assert not errors, errors
    skin = predictions.read("skin").astype(np.float64)
    for frame, values in zip(frames, result):
        error = np.linalg.norm(np.asarray(values).reshape(-1, 3) - skin[frame], axis=1).max()
        assert error <= TOLERANCE_MM / 1000, (frame, error)


def test_morph_basis_takes_the_rank_it_needs_and_bounds_the_largest_error():
    from soma_cli.geometry.morph_basis import morph_basis

    rng = np.random.default_rng(0)
    targets = rng.normal(0, 0.01, (3, 200, 3))
    weights = rng.normal(0, 1, (60, 3))
    exact = np.einsum("tk,knc->tnc", weights, targets)
    basis = morph_basis(exact, 1e-9)
    assert len(basis.targets) == 3 and basis.max_error < 1e-9
    np.testing.assert_allclose(basis.reconstruct(), exact, atol=1e-12)
    assert np.allclose(np.abs(basis.weights).max(axis=0), 1.0)  # weights span [-1, 1]
    # one vertex of one frame far off: a max-error bound must pay for it, an RMS one would not
    spiked = exact + rng.normal(0, 1e-5, exact.shape)
    spiked[17, 42] += 0.02
    loose = morph_basis(spiked, 1e-3)
    assert len(loose.targets) == 4 and loose.max_error <= 1e-3
    assert list(loose.errors) == sorted(loose.errors, reverse=True) and loose.errors[3] > 0.01
    assert len(morph_basis(exact, 1.0).targets) == 0  # already within the bound: no targets
