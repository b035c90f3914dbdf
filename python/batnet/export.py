"""Export BatNet to ONNX and check ONNX Runtime against PyTorch.

    python -m batnet.export --checkpoint RUN/best.pt --out ../models/batnet-tiny-camvid.onnx

The graph: input `image` float32 [batch, 3, H, W], RGB in [0, 1] (normalization is inside);
output `probs` float32 [batch, classes, H, W], softmax class probabilities at the input size.
Batch is dynamic, H and W fixed (default 360 x 480, CamVid as shipped here). Opset 17.

`--weights fp16` (default) stores the weights as float16 behind Cast nodes: the file halves,
ONNX Runtime folds the casts at load, and all arithmetic stays float32. `--weights int8`
stores them as int8 with one float32 scale per output channel (symmetric, weight-only QDQ:
a DequantizeLinear node per weight, activations stay float32): a quarter of fp32, for the full
BatNet (17.8 M parameters: 17 MiB instead of 34 MiB in fp16).

Batch norms that follow a convolution are folded into it in PyTorch first (the exporter would
do it after any rounding), then the weights are rounded to fp16 (or to the int8 grid) in
PyTorch too: the PyTorch model that the check compares against holds exactly the weights of
the file, so "matches to 1e-4" is a statement about the graph, and the rounding's own effect
is measured separately (`evaluate --checkpoint` against `evaluate --onnx`).

Writes MODEL.labels.json beside the model (the chiro-types label-map format): CamVid's, or
with `--data-format sim --data DIR` the sim export's own `label_map.json`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from .data import load_pair, open_source, to_chw_float
from .labels import write_label_map
from .model import BatNet
from .train import config_from_dict

OPSET = 17
TOLERANCE = 1e-4
# Initializers smaller than this stay float32 (BN statistics, biases: nothing to gain).
FP16_MIN_ELEMENTS = 1024
INT8_MAX = 127
WEIGHT_FORMATS = ("fp16", "int8", "fp32")


class WithSoftmax(torch.nn.Module):
    def __init__(self, net: BatNet):
        super().__init__()
        self.net = net

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image).softmax(dim=1)


def load_inference_model(checkpoint: Path) -> BatNet:
    ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
    cfg = config_from_dict(ck["config"])
    cfg = type(cfg)(**{**cfg.__dict__, "aux_head": False})
    model = BatNet(cfg)
    state = {k: v for k, v in ck["model"].items() if not k.startswith("aux.")}
    model.load_state_dict(state)
    return model.eval()


def _fused(conv: torch.nn.Conv2d, bn: torch.nn.BatchNorm2d) -> torch.nn.Conv2d:
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    fused = torch.nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride,
                            conv.padding, conv.dilation, conv.groups, bias=True)
    with torch.no_grad():
        fused.weight.copy_(conv.weight * scale.view(-1, 1, 1, 1))
        bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
        fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias)
    return fused


def _first_leaf(m: torch.nn.Module):
    while isinstance(m, torch.nn.Sequential) and len(m) > 0:
        m = m[0]
    return m


def _last_leaf_slot(m: torch.nn.Module):
    """(parent, index) of the last leaf of nested Sequentials, or None."""
    parent = None
    while isinstance(m, torch.nn.Sequential) and len(m) > 0:
        parent, m = m, m[len(m) - 1]
    return (parent, len(parent) - 1) if parent is not None else None


def fold_batchnorms(model: BatNet) -> int:
    """Fold every batch norm that directly follows a convolution into it (eval mode), the
    same pairs the ONNX exporter folds. Returns how many were folded."""
    from .model import ResidualBlock, SegHead

    def fold_into(parent, idx, bn_owner, bn_idx_or_name) -> None:
        conv = parent[idx]
        bn = (bn_owner[bn_idx_or_name] if isinstance(bn_idx_or_name, int)
              else getattr(bn_owner, bn_idx_or_name))
        parent[idx] = _fused(conv, bn)
        if isinstance(bn_idx_or_name, int):
            bn_owner[bn_idx_or_name] = torch.nn.Identity()
        else:
            setattr(bn_owner, bn_idx_or_name, torch.nn.Identity())

    count = 0
    for m in list(model.modules()):
        if isinstance(m, ResidualBlock):
            m.conv1, m.bn1 = _fused(m.conv1, m.bn1), torch.nn.Identity()
            m.conv2, m.bn2 = _fused(m.conv2, m.bn2), torch.nn.Identity()
            count += 2
        elif isinstance(m, SegHead):
            slot = _last_leaf_slot(m.conv)
            if slot and isinstance(slot[0][slot[1]], torch.nn.Conv2d) and isinstance(m.cls[0], torch.nn.BatchNorm2d):
                fold_into(slot[0], slot[1], m.cls, 0)
                count += 1
        elif isinstance(m, torch.nn.Sequential):
            for i in range(len(m) - 1):
                a, b = m[i], m[i + 1]
                if isinstance(a, torch.nn.Conv2d) and isinstance(b, torch.nn.BatchNorm2d):
                    fold_into(m, i, m, i + 1)
                    count += 1
                    continue
                slot = _last_leaf_slot(a)
                first = _first_leaf(b)
                if (slot and isinstance(slot[0][slot[1]], torch.nn.Conv2d)
                        and isinstance(first, torch.nn.BatchNorm2d)):
                    owner = b
                    while isinstance(owner[0], torch.nn.Sequential):
                        owner = owner[0]
                    fold_into(slot[0], slot[1], owner, 0)
                    count += 1
    return count


def round_weights_fp16(model: torch.nn.Module) -> None:
    """What the fp16 file holds, in place: every large floating parameter rounded to fp16."""
    with torch.no_grad():
        for p in model.parameters():
            if p.dim() > 1 and p.numel() >= FP16_MIN_ELEMENTS:
                p.copy_(p.half().float())


def int8_quantize(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric int8 per output channel (axis 0): `w ~ q * scale` with `q` in [-127, 127]
    and one float32 scale per row (an all-zero row gets scale 1)."""
    flat = np.asarray(w, dtype=np.float32).reshape(w.shape[0], -1)
    scale = (np.abs(flat).max(axis=1) / np.float32(INT8_MAX)).astype(np.float32)
    scale[scale == 0] = 1.0
    q = np.clip(np.rint(flat / scale[:, None]), -INT8_MAX, INT8_MAX).astype(np.int8)
    return q.reshape(w.shape), scale


def int8_dequantize(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """What ONNX's DequantizeLinear (zero point 0, axis 0) computes, in float32."""
    return q.astype(np.float32) * scale.reshape(-1, *([1] * (q.ndim - 1)))


def round_weights_int8(model: torch.nn.Module) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """What the int8 file holds, in place: every large floating parameter (the same ones as
    fp16 rounds) replaced by its dequantized int8 value. Returns `{parameter name: (q,
    scale)}` for `weights_to_int8`, so that the file stores exactly these integers."""
    quant = {}
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() > 1 and p.numel() >= FP16_MIN_ELEMENTS:
                q, scale = int8_quantize(p.detach().cpu().numpy())
                p.copy_(torch.from_numpy(int8_dequantize(q, scale)))
                quant[name] = (q, scale)
    return quant


def weights_to_int8(model_proto: onnx.ModelProto, quant: dict[str, tuple[np.ndarray, np.ndarray]]) -> int:
    """Replace each float initializer named like a parameter in `quant` (the exporter keeps
    parameter names; the graph wraps the network as `net`) by int8 + scale behind a
    DequantizeLinear. Initializers not found stay float32. Returns how many were replaced;
    raises if one does not hold its rounded values (the reference would be off)."""
    graph = model_proto.graph
    keep, deq = [], []
    for init in graph.initializer:
        entry = quant.get(init.name.removeprefix("net."))
        if entry is None or init.data_type != TensorProto.FLOAT:
            keep.append(init)
            continue
        q, scale = entry
        arr = numpy_helper.to_array(init)
        if arr.shape != q.shape or not np.array_equal(arr, int8_dequantize(q, scale)):
            raise SystemExit(f"initializer {init.name} does not hold its rounded int8 weights")
        keep.append(numpy_helper.from_array(q, init.name + "_int8"))
        keep.append(numpy_helper.from_array(scale, init.name + "_scale"))
        deq.append(helper.make_node("DequantizeLinear", [init.name + "_int8", init.name + "_scale"],
                                    [init.name], axis=0))
    del graph.initializer[:]
    graph.initializer.extend(keep)
    nodes = list(graph.node)
    del graph.node[:]
    graph.node.extend(deq + nodes)
    return len(deq)


def weights_to_fp16(model_proto: onnx.ModelProto) -> None:
    graph = model_proto.graph
    keep, casts = [], []
    for init in graph.initializer:
        if (init.data_type != TensorProto.FLOAT or len(init.dims) < 2
                or np.prod(init.dims) < FP16_MIN_ELEMENTS):
            keep.append(init)
            continue
        arr = numpy_helper.to_array(init).astype(np.float16)
        half = numpy_helper.from_array(arr, init.name + "_fp16")
        keep.append(half)
        casts.append(helper.make_node("Cast", [half.name], [init.name], to=TensorProto.FLOAT))
    del graph.initializer[:]
    graph.initializer.extend(keep)
    nodes = list(graph.node)
    del graph.node[:]
    graph.node.extend(casts + nodes)


def export(model: BatNet, out: Path, hw: tuple[int, int], fp16: bool, meta: dict,
           int8: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> None:
    """`int8`: what `round_weights_int8` returned (the model already holds those weights);
    it takes precedence over `fp16`."""
    wrapped = WithSoftmax(model).eval()
    dummy = torch.rand(1, 3, *hw)
    torch.onnx.export(
        wrapped, (dummy,), str(out), opset_version=OPSET, input_names=["image"],
        output_names=["probs"], dynamic_axes={"image": {0: "batch"}, "probs": {0: "batch"}},
        do_constant_folding=True, dynamo=False,
    )
    proto = onnx.load(str(out))
    n_bn = sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())
    n_bn_graph = sum(n.op_type == "BatchNormalization" for n in proto.graph.node)
    if n_bn_graph != n_bn:
        raise SystemExit(f"the exporter folded {n_bn - n_bn_graph} batch norms that "
                         "fold_batchnorms missed: the fp16 reference would not be exact")
    if int8 is not None:
        n = weights_to_int8(proto, int8)
        if n != len(int8):
            print(f"note: {len(int8) - n} of {len(int8)} int8-rounded weights are not initializers "
                  "of their own name and stay float32")
    elif fp16:
        weights_to_fp16(proto)
    # The exporter leaves the output's class and spatial dims symbolic; consumers validate
    # them against the label map, so they are written out.
    out_dims = proto.graph.output[0].type.tensor_type.shape.dim
    for d, v in zip(out_dims[1:], (model.cfg.num_classes, *hw)):
        d.ClearField("dim_param")
        d.dim_value = v
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, str(v)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))


def compare(model: BatNet, onnx_path: Path, inputs: np.ndarray) -> float:
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"image": inputs})[0]
    with torch.no_grad():
        want = WithSoftmax(model)(torch.from_numpy(inputs)).numpy()
    if got.shape != want.shape:
        raise SystemExit(f"ONNX output {got.shape} != PyTorch {want.shape}")
    return float(np.abs(got - want).max())


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--size", type=int, nargs=2, default=(360, 480), metavar=("H", "W"))
    ap.add_argument("--weights", choices=WEIGHT_FORMATS, default="fp16")
    ap.add_argument("--data-format", default="camvid", choices=("camvid", "sim"),
                    help="the data set the model was trained on: its label map is written, and two of "
                         "its val images are part of the check")
    ap.add_argument("--data", type=Path, default=None, help="as for train")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--torch-weights", type=Path, default=None,
                    help="also write the PyTorch weights (fp16 state dict with config, no optimizer) "
                         "here, for continuing training later with train --init")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    source = open_source(args.data_format, args.data)
    model = load_inference_model(args.checkpoint)
    if model.cfg.num_classes != source.num_classes:
        raise SystemExit(f"{args.checkpoint} has {model.cfg.num_classes} classes, the {source.fmt} label map "
                         f"{source.num_classes}")
    ck = torch.load(args.checkpoint, map_location="cpu", weights_only=False)
    if args.torch_weights is not None:
        half = {k: (v.half() if v.is_floating_point() else v) for k, v in ck["model"].items()}
        keep = {k: ck[k] for k in ("config", "epoch", "val_miou", "train_seconds") if k in ck}
        torch.save({"model": half, **keep}, args.torch_weights)
        print(f"wrote {args.torch_weights} (fp16 PyTorch weights, epoch {ck.get('epoch', '?')})")
    folded = fold_batchnorms(model)
    int8 = None
    if args.weights == "fp16":
        round_weights_fp16(model)
    elif args.weights == "int8":
        int8 = round_weights_int8(model)
    meta = {
        "chiro.input": "image: float32 [batch, 3, H, W], RGB in [0, 1], normalization inside",
        "chiro.output": "probs: float32 [batch, classes, H, W], softmax",
        "chiro.weights": args.weights,
        "chiro.epoch": ck.get("epoch", "?"),
        "chiro.val_miou_torch_fp32": ck.get("val_miou", "?"),
        "chiro.label_map": json.dumps(source.label_map, separators=(",", ":")),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    export(model, args.out, tuple(args.size), args.weights == "fp16", meta, int8)
    labels_path = args.out.with_suffix(".labels.json")
    write_label_map(labels_path, source.label_map)

    # Check on two real val images (a batch of 2 exercises the dynamic batch) and on noise.
    pairs = source.pairs("val")[:2]
    imgs = np.stack([to_chw_float(load_pair(*p)[0]) for p in pairs])
    if imgs.shape[2:] != tuple(args.size):
        imgs = np.random.default_rng(0).random((2, 3, *args.size), dtype=np.float32)
    diff_real = compare(model, args.out, imgs)
    noise = np.random.default_rng(1).random((1, 3, *args.size), dtype=np.float32)
    diff_noise = compare(model, args.out, noise)
    size_mb = args.out.stat().st_size / 2**20
    print(f"wrote {args.out} ({size_mb:.1f} MiB, {args.weights} weights, {folded} batch norms "
          f"folded) and {labels_path}")
    print(f"max |ORT - torch| on probs: val images {diff_real:.2e}, noise {diff_noise:.2e} "
          f"(tolerance {TOLERANCE:.0e})")
    if max(diff_real, diff_noise) > TOLERANCE:
        raise SystemExit("ONNX Runtime does not match PyTorch within tolerance")


if __name__ == "__main__":
    main()
