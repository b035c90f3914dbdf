"""`chiro segment` (Rust: chiro-segnet's preprocessing, ONNX Runtime, argmax, PNG writing)
against Python ONNX Runtime on the shipped CamVid model, on the first CamVid val images: the
same labels pixel for pixel (up to near-ties) and the same mIoU through `batnet.evaluate`'s
`--pred-dir` path, which is how the whole val split is scored from `chiro segment` output
(issue 6's check; the card's figure for all 101 images was measured that way too).
"""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from PIL import Image

from batnet.data import camvid_pairs, camvid_root, load_pair, to_chw_float
from batnet.labels import read_label_map
from batnet.metrics import ConfusionMatrix

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "models" / "batnet-tiny-camvid.onnx"
IMAGES = 6
# Pixels whose top two classes are within the 1e-4 probability tolerance may flip.
MAX_LABEL_FLIPS = 1e-4


def _ort_library() -> Path:
    libs = sorted((Path(ort.__file__).parent / "capi").glob("libonnxruntime.so*"))
    if not libs:
        pytest.skip(f"no libonnxruntime beside the onnxruntime package in {Path(ort.__file__).parent}")
    return libs[0]


def test_chiro_segment_matches_python_onnxruntime(tmp_path, chiro_binary):
    if chiro_binary is None:
        pytest.skip("no chiro binary (build it, or set CHIRO_BIN)")
    root = camvid_root()
    if not (root / "val").is_dir():
        pytest.skip(f"CamVid not found at {root} (set CHIRO_DATA_DIR)")
    pairs = camvid_pairs(root, "val")[:IMAGES]
    inp, out = tmp_path / "in", tmp_path / "out"
    inp.mkdir()
    for img, _ in pairs:
        shutil.copyfile(img, inp / img.name)
    env = {"ORT_DYLIB_PATH": str(_ort_library()), "PATH": "/usr/bin:/bin"}
    run = subprocess.run([str(Path(chiro_binary).resolve()), "segment", "--model", str(MODEL), "--input", str(inp),
                          "--output", str(out), "--threads", "2"],
                         capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert run.returncode == 0, run.stderr

    labels = read_label_map(MODEL.with_suffix(".labels.json"))
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    opts.add_session_config_entry("session.disable_quant_qdq", "1")
    sess = ort.InferenceSession(str(MODEL), opts, providers=["CPUExecutionProvider"])
    n = len(labels["classes"])
    cm_rust, cm_py = ConfusionMatrix(n, labels["ignore_id"]), ConfusionMatrix(n, labels["ignore_id"])
    for img, lbl in pairs:
        rgb, gt = load_pair(img, lbl)
        want = sess.run(None, {"image": to_chw_float(rgb)[None]})[0][0].argmax(0)
        got = np.asarray(Image.open(out / img.name))
        assert got.shape == gt.shape and got.dtype == np.uint8, f"{img.name}: {got.shape} {got.dtype}"
        assert (out / f"{img.stem}.color.png").is_file(), f"no colorized {img.stem}.color.png"
        flips = float(np.mean(got != want))
        assert flips <= MAX_LABEL_FLIPS, f"{img.name}: {100 * flips:.3f} % of labels differ from Python"
        cm_rust.update(gt, got)
        cm_py.update(gt, want)
    assert abs(cm_rust.miou() - cm_py.miou()) < 1e-4, (cm_rust.miou(), cm_py.miou())
