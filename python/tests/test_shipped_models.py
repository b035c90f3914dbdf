"""The shipped BatNet ONNX models (`models/`), checked with ONNX Runtime alone (no torch):

- interface: input `image` [batch, 3, H, W], output `probs` [batch, classes, H, W], a label
  map beside each model that agrees with it;
- PyTorch parity: the committed reference (`tests/data/MODEL.reference.json`, written by
  `python -m batnet.reference` from PyTorch) matched to 1e-4 in probability and in labels,
  on a synthetic input and on a CamVid val image;
- accuracy: val mIoU with ONNX Runtime at least the recorded value (less a small margin);
  for a model trained on chiro-sim, mIoU on the held-out sim frames stored in
  `tests/data/MODEL.frames/` (RGB and true labels, from a seed the model never saw).
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from PIL import Image

from batnet.data import camvid_pairs, camvid_root, load_pair, synthetic_image, to_chw_float
from batnet.labels import read_label_map
from batnet.metrics import ConfusionMatrix

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "models"
DATA = Path(__file__).resolve().parent / "data"
PROB_TOL = 1e-4
# Where two classes are within 2 x PROB_TOL of each other the argmax may legitimately flip.
MAX_LABEL_FLIPS = 1e-4
MIOU_MARGIN = 0.005

REFERENCES = sorted(DATA.glob("*.reference.json"))


def test_every_shipped_model_has_a_reference():
    shipped = sorted(p.name for p in MODELS.glob("*.onnx"))
    assert shipped, f"no ONNX model in {MODELS}"
    referenced = sorted(json.loads(p.read_text())["model"] for p in REFERENCES)
    assert shipped == referenced


@pytest.fixture(scope="module", params=REFERENCES, ids=lambda p: p.name.split(".")[0])
def shipped(request):
    ref = json.loads(request.param.read_text())
    path = MODELS / ref["model"]
    assert path.exists(), f"{path} is referenced by {request.param.name} but not shipped"
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    assert digest == ref["model_sha256"], (
        f"{path.name} changed since its reference was written: rerun python -m batnet.reference")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    # As chiro-segnet loads models: constant DequantizeLinear (int8 weights) folded at load.
    opts.add_session_config_entry("session.disable_quant_qdq", "1")
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    labels = read_label_map(path.with_suffix(".labels.json"))
    return ref, sess, labels


def test_interface_matches_label_map(shipped):
    ref, sess, labels = shipped
    (inp,), (out,) = sess.get_inputs(), sess.get_outputs()
    assert inp.name == "image" and out.name == "probs"
    assert inp.type == out.type == "tensor(float)"
    assert isinstance(inp.shape[0], str) and isinstance(out.shape[0], str), "batch must be dynamic"
    assert inp.shape[1:] == [3, *ref["input_hw"]]
    assert out.shape[1:] == [len(labels["classes"]), *ref["input_hw"]]
    assert labels.get("ignore_id") not in {c["id"] for c in labels["classes"]}


def _check_against_reference(sess, ref, name, chw):
    probs = sess.run(None, {"image": chw[None]})[0][0]
    np.testing.assert_allclose(probs.sum(0), 1.0, atol=1e-5)
    yx = np.array(ref["pixels_yx"])
    want = np.array(ref["inputs"][name]["probs"], dtype=np.float32)
    got = probs[:, yx[:, 0], yx[:, 1]].T
    diff = float(np.abs(got - want).max())
    assert diff <= PROB_TOL, f"{name}: max |ORT - torch| = {diff:.2e}"
    want_labels = np.asarray(Image.open(DATA / ref["inputs"][name]["labels_png"]))
    flips = float(np.mean(probs.argmax(0) != want_labels))
    assert flips <= MAX_LABEL_FLIPS, f"{name}: {100 * flips:.3f}% of labels differ from torch"


def test_synthetic_input_matches_torch(shipped):
    ref, sess, _ = shipped
    _check_against_reference(sess, ref, "synthetic", synthetic_image(*ref["input_hw"]))


def _camvid_or_skip():
    root = camvid_root()
    if not (root / "val").is_dir():
        pytest.skip(f"CamVid not found at {root} (set CHIRO_DATA_DIR): real-image checks skipped")
    return root


def test_real_image_matches_torch(shipped):
    ref, sess, _ = shipped
    name = next(k for k in ref["inputs"] if k != "synthetic")
    if "image_png" in ref["inputs"][name]:
        rgb = np.asarray(Image.open(DATA / ref["inputs"][name]["image_png"]).convert("RGB"))
        _check_against_reference(sess, ref, name, to_chw_float(rgb))
        return
    root = _camvid_or_skip()
    name = next(k for k in ref["inputs"] if k != "synthetic")
    rgb, _ = load_pair(root / "val" / name, root / "valannot" / name)
    _check_against_reference(sess, ref, name, to_chw_float(rgb))


def test_dynamic_batch_gives_the_same_result(shipped):
    ref, sess, _ = shipped
    x = synthetic_image(*ref["input_hw"])
    batch = np.stack([x, x[:, ::-1].copy()])
    both = sess.run(None, {"image": batch})[0]
    one = sess.run(None, {"image": batch[1:]})[0]
    np.testing.assert_allclose(both[1:], one, atol=1e-5)


def test_stored_sim_frames_miou_holds(shipped):
    ref, sess, labels = shipped
    if ref.get("dataset") != "sim":
        pytest.skip(f"{ref['model']} is not a sim model")
    ignore = ref["ignore_id"]
    assert ignore not in {c["id"] for c in labels["classes"]}
    cm = ConfusionMatrix(len(labels["classes"]), ignore)
    frames = DATA / ref["frames_dir"]
    assert len(ref["frames"]) >= 4
    for name in ref["frames"]:
        rgb = np.asarray(Image.open(frames / f"{name}.rgb.png").convert("RGB"))
        gt = np.asarray(Image.open(frames / f"{name}.labels.png"))
        assert rgb.shape[:2] == gt.shape == tuple(ref["input_hw"]), name
        probs = sess.run(None, {"image": to_chw_float(rgb)[None]})[0][0]
        cm.update(gt, probs.argmax(0))
    assert cm.miou() >= ref["frames_miou_onnx"] - MIOU_MARGIN, (
        f"held-out sim frames mIoU {100 * cm.miou():.2f} < recorded {100 * ref['frames_miou_onnx']:.2f}")


def test_camvid_val_miou_holds(shipped):
    """All of val, or for a model too slow for that in CI (the full BatNet) the first
    `ci_val_images` val images, against the figure `batnet.reference` recorded for them."""
    ref, sess, labels = shipped
    if "val_miou_onnx" not in ref or ref.get("dataset", "camvid") != "camvid":
        pytest.skip(f"{ref['model']} has no CamVid val figure")
    root = _camvid_or_skip()
    cm = ConfusionMatrix(len(labels["classes"]), labels["ignore_id"])
    h, w = ref["input_hw"]
    pairs = camvid_pairs(root, "val")
    want = ref["val_miou_onnx"]
    if "ci_val_images" in ref:
        pairs, want = pairs[: ref["ci_val_images"]], ref["ci_val_miou_onnx"]
    for img, lbl in pairs:
        rgb, gt = load_pair(img, lbl)
        if rgb.shape[:2] != (h, w):
            pytest.fail(f"{img.name} is {rgb.shape[:2]}, the model takes {(h, w)}")
        probs = sess.run(None, {"image": to_chw_float(rgb)[None]})[0][0]
        cm.update(gt, probs.argmax(0))
    assert cm.miou() >= want - MIOU_MARGIN, (
        f"val mIoU {100 * cm.miou():.2f} on {len(pairs)} images < recorded {100 * want:.2f}")
