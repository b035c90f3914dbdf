"""BatNet in PyTorch (needs torch: run with the training venv, never in CI):

    cd python && PYTHONPATH=. ../.venv-train/bin/python -m pytest -q batnet/tests
"""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
import torch.nn.functional as F  # noqa: E402

from batnet.export import WithSoftmax, fold_batchnorms, round_weights_fp16  # noqa: E402
from batnet.model import (  # noqa: E402
    ABLATIONS, PAPER_PARAMS, BatNet, adaptive_max_pool, count_parameters, make_config,
)

torch.set_num_threads(2)
SMALL = (96, 128)  # H, W: small but deep enough for 1/32 and DAPPM's pools


@pytest.mark.parametrize("name", sorted(PAPER_PARAMS))
def test_parameter_counts_within_ten_percent_of_table_1(name):
    n = count_parameters(BatNet(make_config(name)))
    assert abs(n - PAPER_PARAMS[name]) / PAPER_PARAMS[name] < 0.10, n


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_every_table_2_variant_trains_one_step(ablation):
    torch.manual_seed(0)
    model = BatNet(make_config("batnet-tiny", ablation))
    x = torch.rand(2, 3, *SMALL)
    y = torch.randint(0, 11, (2, *SMALL))
    logits, aux = model(x, with_aux=True)
    assert logits.shape == (2, 11, *SMALL) and aux.shape == logits.shape
    loss = F.cross_entropy(logits, y) + 0.4 * F.cross_entropy(aux, y)
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_variants_differ_where_they_should():
    attn = lambda abl: type(BatNet(make_config("batnet-tiny", abl)).seg4.attn_l).__name__  # noqa: E731
    assert attn("sa") == "MultiHeadSelfAttention"
    assert attn("mhea") == "MultiHeadExternalAttention"
    assert attn("nla") == "NeuroLikeAttention"
    high = lambda abl: type(BatNet(make_config("batnet-tiny", abl)).seg5.attn_h).__name__  # noqa: E731
    assert high("nla") == "NeuroLikeAttention" and high("nla-dra") == "DualResolutionAttention"
    ffn = lambda abl: type(BatNet(make_config("batnet-tiny", abl)).seg5.ffn_l).__name__  # noqa: E731
    assert ffn("nla-dra-fcffn") == "FcFFN" and ffn("nla-dra") == "ConvFFN"


def test_nla_memory_has_s_times_h_rows():
    m = BatNet(make_config("batnet-tiny"))
    assert m.seg5.attn_l.k.shape[0] == 64 * 8
    assert m.seg5.attn_h.grid ** 2 == 64


@pytest.mark.parametrize("hw", [(12, 15), (8, 8), (23, 30), (5, 7)])
def test_sliced_adaptive_max_pool_equals_torch(hw):
    x = torch.randn(2, 4, *hw)
    assert torch.equal(adaptive_max_pool(x, 8 if min(hw) >= 8 else 4),
                       F.adaptive_max_pool2d(x, 8 if min(hw) >= 8 else 4))


def test_branch_resolutions():
    m = BatNet(make_config("batnet-tiny")).eval()
    seen = {}
    m.seg4.register_forward_hook(lambda mod, i, o: seen.update(s4=(o[0].shape, o[1].shape)))
    m.seg3_low.register_forward_hook(lambda mod, i, o: seen.update(s3=o.shape))
    with torch.no_grad():
        m(torch.rand(1, 3, 256, 320))
    assert seen["s3"][2:] == (16, 20)  # 1/16
    assert seen["s4"][0][2:] == (32, 40) and seen["s4"][1][2:] == (8, 10)  # 1/8 and 1/32


def test_folding_and_fp16_rounding_keep_the_function():
    torch.manual_seed(0)
    m = BatNet(make_config("batnet-tiny", aux_head=False))
    # Non-trivial BN statistics, as after training.
    m.train()
    with torch.no_grad():
        for _ in range(3):
            m(torch.rand(2, 3, *SMALL))
    m.eval()
    x = torch.rand(1, 3, *SMALL)
    with torch.no_grad():
        want = WithSoftmax(m)(x)
        assert fold_batchnorms(m) == 20
        folded = WithSoftmax(m)(x)
        round_weights_fp16(m)
        rounded = WithSoftmax(m)(x)
    assert (folded - want).abs().max() < 1e-4
    assert (rounded - want).abs().max() < 5e-2
    assert np.mean((rounded.argmax(1) == want.argmax(1)).numpy()) > 0.99
