"""Models: shapes, parameter counts, the +-10% baseline match, attention, foveation."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from dail_jax.training.config import load_config
from dail_jax.models import count_model_params, get_model, resolved_hidden
from dail_jax.models.foveation import foveate
from dail_jax.models.gaze_mdn import select_gaze
from dail_jax.models.pipeline import make_infer

from _helpers import ROOT

CFG = os.path.join(ROOT, "experiments", "configs", "")
# Tests check values, not speed: skip XLA's slow backend passes (4x faster CPU compiles).
FAST = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
TASK_SPECS = [
    "pick.py",
    "box_push.py",
    "change_hands.py",
    "knot_tying.py:pick_up",
    "knot_tying.py:grasp",
    "knot_tying.py:pull_out",
    "knot_tying.py:release_and_pick",
]


@pytest.fixture(scope="module")
def smoke():
    return load_config(CFG + "pick.py:smoke")


def _inputs(cfg, b=3):
    c = cfg.model.crop_size
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    return jax.random.uniform(k1, (b, c, c, 3)), jax.random.normal(k2, (b, 22))


_APPLY = {}


def _jitted(name, cfg):
    """One compiled apply per model for the whole module (compiles dominate CPU test time)."""
    if name not in _APPLY:
        model = get_model(name, cfg)
        _APPLY[name] = (
            model,
            model.init(jax.random.PRNGKey(0)),
            jax.jit(
                model.apply, static_argnames=("train", "return_attention"), compiler_options=FAST
            ),
        )
    return _APPLY[name]


@pytest.mark.parametrize("name", ["transformer", "baseline", "baseline_gap"])
def test_policy_output_shapes(smoke, name):
    model, params, apply = _jitted(name, smoke)
    crop, state = _inputs(smoke)
    out = apply(params, crop, state, return_attention=(name == "transformer"))
    assert out["action"].shape == (3, 14) and out["gripper_logit"].shape == (3, 2)
    assert out["action"].dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(out["action"])))
    if name != "transformer":
        with pytest.raises(ValueError, match="no attention"):
            model.apply(params, crop, state, return_attention=True)


def _conv_count(cin, channels):
    # per block: conv3x3 (cin->c, +bias), LN (2c), conv3x3 (c->c, +bias), LN (2c)
    n = 0
    for c in channels:
        n += 9 * cin * c + c + 2 * c + 9 * c * c + c + 2 * c
        cin = c
    return n


def _transformer_count(m):
    d, ff, layers = m.d_model, m.d_ff, m.num_layers
    n = _conv_count(3, m.conv_channels)
    n += (1 + 22) * d + d  # state token projection (scalar + one-hot -> d)
    per_layer = 4 * (d * d + d) + (d * ff + ff) + (ff * d + d) + 2 * 2 * d  # q,k,v,o; FFN; 2 LN
    n += layers * per_layer
    n += 23 * d * m.mlp_hidden + m.mlp_hidden + m.mlp_hidden * 16 + 16  # flatten -> hidden -> 16
    return n


@pytest.mark.parametrize("spec", ["pick.py", "knot_tying.py:pick_up", "pick.py:smoke"])
def test_transformer_param_count_by_hand(spec):
    cfg = load_config(CFG + spec)
    assert count_model_params("transformer", cfg) == _transformer_count(cfg.model)


def test_paper_sizes_pick():
    # Our config's numbers: conv 5 blocks [8,16,16,32,64]: 840 + 3,552 + 4,704 + 14,016 + 55,680
    # = 78,792; tokens 23*64 + 64 = 1,536; per layer 4*(64*64+64) + (64*256+256) + (256*64+64)
    # + 4*64 = 49,984, x3 = 149,952;
    # head 1472*200+200 + 200*16+16 = 297,816  ->  78,792 + 1,536 + 149,952 + 297,816 = 528,096
    cfg = load_config(CFG + "pick.py")
    assert _conv_count(3, (8, 16, 16, 32, 64)) == 78792
    assert count_model_params("transformer", cfg) == 528096


@pytest.mark.parametrize("spec", TASK_SPECS + ["pick.py:smoke"])
def test_baselines_within_10_percent(spec):
    cfg = load_config(CFG + spec)
    t = count_model_params("transformer", cfg)
    for name in ("baseline", "baseline_gap"):
        n = count_model_params(name, cfg)
        assert abs(n - t) <= 0.10 * t, (spec, name, n, t)
    # knot tying's 400-wide head makes the Transformer (and so the baselines) bigger
    if "knot" in spec:
        assert t > count_model_params("transformer", load_config(CFG + "pick.py"))


def test_explicit_baseline_hidden_is_used():
    cfg = load_config(CFG + "pick.py:smoke")
    cfg.model.baseline_hidden = 7
    assert resolved_hidden("baseline", cfg) == 7
    # flatten (1x1x16 at a 16x16 crop) + 22 state -> 7 -> 16
    conv = _conv_count(3, cfg.model.conv_channels)
    assert count_model_params("baseline", cfg) == conv + (16 + 22) * 7 + 7 + 7 * 16 + 16
    # baseline_gap: GAP (last conv width) + 22 state -> 4 hidden layers of 5 -> 16
    cfg.model.baseline_gap_hidden = 5
    c = cfg.model.conv_channels[-1]
    assert resolved_hidden("baseline_gap", cfg) == 5
    assert (
        count_model_params("baseline_gap", cfg)
        == conv + (c + 22) * 5 + 5 + 3 * (5 * 5 + 5) + 5 * 16 + 16
    )


def test_attention_weights(smoke):
    _, params, apply = _jitted("transformer", smoke)
    crop, state = _inputs(smoke)
    out = apply(params, crop, state, return_attention=True)
    att = np.asarray(out["attention"])
    m = smoke.model
    assert att.shape == (m.num_layers, 3, m.num_heads, 23, 23)
    np.testing.assert_allclose(att.sum(-1), 1.0, atol=1e-5)
    assert np.all(att >= 0)
    # not uniform: the weights depend on the tokens
    assert att.std() > 1e-4


def test_dropout_only_in_training(smoke):
    cfg = load_config(CFG + "pick.py:smoke")
    cfg.model.dropout = 0.5
    model = get_model("transformer", cfg)
    _, params, _ = _jitted("transformer", smoke)  # same shapes; dropout has no params
    apply = jax.jit(
        model.apply, static_argnames=("train", "return_attention"), compiler_options=FAST
    )
    crop, state = _inputs(cfg)
    t1 = apply(params, crop, state, train=True, rng=jax.random.PRNGKey(1))["action"]
    t2 = apply(params, crop, state, train=True, rng=jax.random.PRNGKey(2))["action"]
    t1b = apply(params, crop, state, train=True, rng=jax.random.PRNGKey(1))["action"]
    assert not np.allclose(np.asarray(t1), np.asarray(t2))
    np.testing.assert_array_equal(np.asarray(t1), np.asarray(t1b))
    # outside training the dropout model is the dropout-free one (same params, no rng needed)
    ev = apply(params, crop, state, train=False)["action"]
    ref = get_model("transformer", smoke).apply(params, crop, state)["action"]
    np.testing.assert_allclose(np.asarray(ev), np.asarray(ref), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(t1), np.asarray(ev))
    with pytest.raises(ValueError, match="needs an rng"):
        model.apply(params, crop, state, train=True)


@pytest.mark.parametrize(
    "name,field", [("baseline", "baseline_dropout"), ("baseline_gap", "baseline_gap_dropout")]
)
def test_baseline_dropout_train_vs_eval(smoke, name, field):
    """A baseline with dropout > 0: two train-mode calls with different rngs differ, eval mode is
    deterministic and equals the dropout-free model (dropout has no params)."""
    cfg = load_config(CFG + "pick.py:smoke")
    assert cfg.model[field] == 0.0  # the default keeps the paper's dropout-free baselines
    cfg.model[field] = 0.5
    model = get_model(name, cfg)
    _, params, ref_apply = _jitted(name, smoke)
    apply = jax.jit(
        model.apply, static_argnames=("train", "return_attention"), compiler_options=FAST
    )
    crop, state = _inputs(cfg)
    t1 = np.asarray(apply(params, crop, state, train=True, rng=jax.random.PRNGKey(1))["action"])
    t2 = np.asarray(apply(params, crop, state, train=True, rng=jax.random.PRNGKey(2))["action"])
    assert not np.allclose(t1, t2)
    e1 = np.asarray(apply(params, crop, state, train=False)["action"])
    e2 = np.asarray(apply(params, crop, state, train=False)["action"])
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_allclose(
        e1, np.asarray(ref_apply(params, crop, state)["action"]), rtol=1e-5, atol=1e-6
    )
    assert not np.allclose(t1, e1)
    with pytest.raises(ValueError, match="needs an rng"):
        model.apply(params, crop, state, train=True)


def test_gaze_mdn_outputs(smoke):
    model = get_model("gaze_mdn", smoke)
    params = model.init(jax.random.PRNGKey(0))
    s = smoke.dataset.image_size
    img = jax.random.uniform(jax.random.PRNGKey(3), (2, s, s, 3))
    out = jax.jit(model.apply, compiler_options=FAST)(params, img, jnp.zeros((2, 2)))
    n = smoke.gaze.num_mixtures
    assert out["mu"].shape == (2, n, 2) and out["sigma"].shape == (2, n, 2)
    assert out["rho"].shape == (2, n) and out["log_p"].shape == (2, n)
    assert np.all(np.asarray(out["sigma"]) >= smoke.gaze.sigma_min)
    assert np.all(np.abs(np.asarray(out["rho"])) < 1)
    np.testing.assert_allclose(np.exp(np.asarray(out["log_p"])).sum(-1), 1.0, atol=1e-5)


def test_select_gaze_takes_most_probable_mean():
    mu = jnp.array([[[0.1, 0.2], [0.7, 0.8], [0.4, 0.4]]])
    log_p = jnp.log(jnp.array([[0.2, 0.5, 0.3]]))
    np.testing.assert_allclose(np.asarray(select_gaze({"mu": mu, "log_p": log_p})), [[0.7, 0.8]])


# ----------------------------------------------------------------------------- foveation


def _img(h=32, w=40, c=3, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, c), dtype=np.uint8)


def _reference_crop(img, gx, gy, size):
    """scipy bilinear sampling (order=1, edge clamp) at pixel index gaze_px - size/2 + i."""
    h, w, _ = img.shape
    rows = gy * h - size / 2 + np.arange(size)
    cols = gx * w - size / 2 + np.arange(size)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    return np.stack(
        [
            ndimage.map_coordinates(
                img[..., k].astype(np.float64), [rr, cc], order=1, mode="nearest"
            )
            for k in range(img.shape[2])
        ],
        -1,
    )


def test_foveation_centre_is_exact_slice():
    img = _img()
    # gaze on the pixel corner (col 20, row 16) -> exactly img[16-4:16+4, 20-4:20+4]
    out = foveate(jnp.asarray(img)[None], jnp.array([[20 / 40, 16 / 32]]), 8)
    np.testing.assert_array_equal(np.asarray(out[0]), img[12:20, 16:24].astype(np.float32))


def test_foveation_borders_replicate_edge():
    img = _img()
    out = np.asarray(foveate(jnp.asarray(img)[None], jnp.array([[0.0, 0.0]]), 8)[0])
    # top-left corner gaze: the upper-left quadrant repeats pixel (0, 0),
    # the lower-right quadrant is the image's first 4x4 pixels
    np.testing.assert_array_equal(
        out[:4, :4], np.broadcast_to(img[0, 0].astype(np.float32), (4, 4, 3))
    )
    np.testing.assert_array_equal(out[4:, 4:], img[:4, :4].astype(np.float32))
    # a gaze well outside the image is still defined: every pixel is the corner pixel
    far = np.asarray(foveate(jnp.asarray(img)[None], jnp.array([[5.0, -3.0]]), 8)[0])
    np.testing.assert_array_equal(far, np.broadcast_to(img[0, -1].astype(np.float32), (8, 8, 3)))


def test_foveation_subpixel_matches_reference():
    img = _img(seed=1)
    gaze = np.array([[0.51234, 0.4871], [0.013, 0.991], [0.97, 0.03], [1.0, 1.0]], np.float32)
    out = np.asarray(
        foveate(jnp.asarray(np.broadcast_to(img, (4,) + img.shape)), jnp.asarray(gaze), 10)
    )
    for i, (gx, gy) in enumerate(gaze):
        np.testing.assert_allclose(out[i], _reference_crop(img, gx, gy, 10), atol=1e-3)


def test_foveation_half_pixel_shift_averages_neighbours():
    img = _img()
    base = np.asarray(foveate(jnp.asarray(img)[None], jnp.array([[20 / 40, 16 / 32]]), 4)[0])
    half = np.asarray(foveate(jnp.asarray(img)[None], jnp.array([[20.5 / 40, 16 / 32]]), 4)[0])
    want = 0.5 * (img[14:18, 18:22].astype(np.float32) + img[14:18, 19:23].astype(np.float32))
    np.testing.assert_allclose(half, want, atol=1e-4)
    assert not np.allclose(base, half)


# ----------------------------------------------------------------------------- pipeline


def test_pipeline_infer(smoke):
    infer = jax.jit(make_infer(smoke), static_argnames=("return_attention",), compiler_options=FAST)
    params = {
        "gaze": get_model("gaze_mdn", smoke).init(jax.random.PRNGKey(0)),
        "policy": _jitted("transformer", smoke)[1],
    }
    norm = {
        "state_mean": jnp.zeros(22),
        "state_std": jnp.ones(22),
        "action_mean": jnp.full(14, 0.5),
        "action_std": jnp.full(14, 2.0),
    }
    s = smoke.dataset.image_size
    img = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, s, s, 3), dtype=np.uint8))
    left, right = jnp.zeros((2, 10)), jnp.ones((2, 10))
    out = infer(params, img, left, right, norm, return_attention=True)
    assert out["gaze"].shape == (2, 2) and out["action"].shape == (2, 14)
    assert out["gripper_logit"].shape == (2, 2)
    assert out["attention"].shape[:2] == (smoke.model.num_layers, 2)
    g = np.asarray(out["gaze"])
    assert np.all((g >= 0) & (g <= 1))
    # the denormalisation is applied: action = policy_out * 2 + 0.5
    _, _, apply = _jitted("transformer", smoke)
    crop = foveate(img.astype(jnp.float32) / 255.0, out["gaze"], smoke.model.crop_size)
    raw = apply(
        params["policy"],
        crop,
        jnp.concatenate([out["gaze"], left, right], -1),
        return_attention=True,
    )
    np.testing.assert_allclose(
        np.asarray(out["action"]), np.asarray(raw["action"]) * 2 + 0.5, rtol=1e-5, atol=1e-5
    )
