"""World models: exact parameter counts, config errors, and the observe/imagine interface on tiny models."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from clothwm.config import ConfigError
from worldmodel import cli
from worldmodel.config import ImageConfig, ModelConfig, load_config
from worldmodel.models import abstract_model, build_model, param_table
from worldmodel.tssm import UNROLL

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "worldmodel"

TSSM_TABLE = {  # REFERENCE §5 / Table 3.1 (transition = component sum; the dissertation prints 11,228,397)
    "encoder": 1_551_312,
    "transition": 11_228_424,
    "transition.transformer": 9_846_496,
    "transition.mlps": 1_381_928,
    "decoder": 8_977_299,
    "reward": 734_801,
    "total": 22_491_836,
}
RSSM_TABLE_6CH = {  # Table 3.1, 6 image channels in and out
    "encoder": 691_680,
    "transition": 557_520,
    "transition.gru": 241_200,
    "transition.mlps": 316_320,
    "decoder": 3_799_014,
    "reward": 86_601,
    "total": 5_134_815,
}


def _table(name, **image):
    cfg = load_config(CONFIGS / f"{name}.yaml").model
    if image:
        cfg = dataclasses.replace(cfg, image=dataclasses.replace(cfg.image, **image))
    return param_table(abstract_model(cfg))


def test_tssm_counts_match_the_dissertation():
    table = _table("tssm")
    for key, n in TSSM_TABLE.items():
        assert table[key] == n, key
    for i in range(4):
        assert table[f"transition.transformer.layer{i}"] == 2_461_624


def test_rssm_counts_match_table_3_1():
    table = _table("rssm", inputs=("rgb", "goal_rgb"), outputs=("rgb", "goal_rgb"))
    for key, n in RSSM_TABLE_6CH.items():
        assert table[key] == n, key
    table3 = _table("rssm")
    assert (table3["encoder"], table3["decoder"]) == (690_144, 3_795_555)


def test_variant_counts():
    two = _table("tssm-2layer")
    assert two["transition.transformer"] == 2 * 2_461_624
    assert _table("tssm-mse-reward")["reward"] == 734_801
    assert _table("tssm-small-reward")["reward"] == 632 * 200 + 200 + 200 * 200 + 200 + 201
    cat = _table("tssm-categorical")
    # 1024-way stats instead of 64: posterior/prior output layers and the token input layer grow.
    assert cat["transition.mlps"] == 1_381_928 + 2 * 600 * (1024 - 64) + 2 * (1024 - 64) + 600 * (1024 - 32)
    d2m = _table("tssm", inputs=("depth",), outputs=("mask",))
    assert d2m["encoder"] == 1_551_312 - 2 * 16 * 48 and d2m["decoder"] == 8_977_299 - 2 * (36 * 48 + 1)


def test_host_kernel_init_matches_flax_default_distribution():
    from worldmodel.layers import lecun_normal

    key = jax.random.key(3)
    for shape in [(600, 1024), (4, 4, 32, 64)]:
        ours = np.asarray(lecun_normal(key, shape))
        fan_in = int(np.prod(shape[:-1]))
        assert ours.shape == shape and ours.dtype == np.float32
        assert abs(ours.std() * np.sqrt(fan_in) - 1.0) < 0.02
        assert np.abs(ours).max() * np.sqrt(fan_in) <= 2.0 / 0.87962566103423978 + 1e-6  # truncated at 2 std
        np.testing.assert_array_equal(ours, np.asarray(lecun_normal(key, shape)))
    assert not np.array_equal(lecun_normal(key, (8, 8)), lecun_normal(jax.random.key(4), (8, 8)))
    # Traced keys (eval_shape, jit) fall back to Flax's initialiser and give the same shapes.
    traced = jax.jit(lambda k: lecun_normal(k, (8, 16)))(key)
    assert traced.shape == (8, 16) and np.isfinite(np.asarray(traced)).all()


def test_info_cli_prints_table(capsys):
    assert cli.main(["info", "--config", str(CONFIGS / "tssm.yaml")]) == 0
    out = capsys.readouterr().out
    assert "22,491,836" in out and "9,846,496" in out and "1,551,312" in out


@pytest.mark.parametrize("override, key", [
    ("model.tssm.layerz=3", "model.tssm.layerz"),
    ("model.decoder.kernels=[5,5,6]", "model.decoder.kernels"),
    ("model.image.size=32", "model.encoder.kernels"),
    ("model.image.size=72", "model.decoder.kernels"),
    ("model.image.inputs=[rgbd]", "model.image.inputs"),
    ("model.tssm.stoch=beta", "model.tssm.stoch"),
    ("optim.name=adam", "optim.weight_decay"),
    ("loss.overshooting_distance=2", "loss.overshooting_distance"),
    ("model.activation_dtype=bfloat16", "model.activation_dtype"),  # without compute_dtype bfloat16
])
def test_bad_config_names_the_key(override, key):
    with pytest.raises(ConfigError, match=key.replace("[", r"\[")):
        load_config(CONFIGS / "tssm.yaml", [override])


def test_bad_config_cli_exits_cleanly(capsys):
    assert cli.main(["info", "--config", str(CONFIGS / "tssm.yaml"), "--set", "model.tssm.heads=0"]) == 2
    assert "model.tssm.heads" in capsys.readouterr().err


def test_partial_section_keeps_kind_defaults():
    cfg = load_config(CONFIGS / "tssm-tiny.yaml", ["model.encoder={act: relu}"]).model
    assert cfg.encoder.channels == (48, 96, 192, 384) and cfg.encoder.act == "relu"
    assert ModelConfig(kind="rssm").decoder.embed == 1024


# --- interface on tiny models ---------------------------------------------------------------------------

B, T, K = 2, 6, 3


@pytest.fixture(scope="module", params=["tssm-tiny", "rssm-tiny"])
def tiny(request):
    cfg = load_config(CONFIGS / f"{request.param}.yaml").model
    model = build_model(cfg, seed=1)
    observe = jax.jit(lambda i, a, f: model.observe(i, a, f))
    infer = jax.jit(lambda i, a, f: model.infer(i, a, f)[:2])
    imagine = jax.jit(lambda c, a, k: model.imagine(c, a, k))
    return model, observe, infer, imagine


def _inputs(seed=0, first_at=None):
    k1, k2 = jax.random.split(jax.random.key(seed))
    images = jax.random.uniform(k1, (B, T, 64, 64, 3)) - 0.5
    actions = jax.random.uniform(k2, (B, T, 4), minval=-1, maxval=1)
    is_first = jnp.zeros((B, T), bool)
    if first_at is not None:
        is_first = is_first.at[:, first_at].set(True)
    return images, actions, is_first


def _close(a, b, tol=1e-5):
    jax.tree.map(lambda x, y: np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=tol, rtol=tol), a, b)


def test_prior_reward_term_trains_the_reward_planning_scores(tiny):
    """``loss.prior_reward_scale`` adds the reward loss of the prior states (those imagination gives the reward head)
    to the loss, and its gradient reaches the networks that make the prior, not just the reward head."""
    from worldmodel.config import LossConfig
    from worldmodel.losses import world_model_loss

    model = tiny[0]
    images, actions, is_first = _inputs(first_at=3)
    batch = {"images": images, "targets": images, "actions": actions, "is_first": is_first,
             "rewards": jax.random.uniform(jax.random.key(5), (B, T), minval=-0.5, maxval=0.5)}
    key = jax.random.key(0)
    loss = lambda m, s: world_model_loss(m, batch, key, 0, m.cfg, LossConfig(prior_reward_scale=s))  # noqa: E731
    base, m0 = loss(model, 0.0)
    both, m1 = loss(model, 0.5)
    assert "prior_reward_loss" not in m0 and float(m1["prior_reward_mse"]) > 0
    np.testing.assert_allclose(both, base + 0.5 * m1["prior_reward_loss"], rtol=1e-5)
    grads = nnx.grad(lambda m: loss(m, 1.0)[0] - loss(m, 0.0)[0])(model)
    moved = {path[0].key for path, g in jax.tree_util.tree_leaves_with_path(grads) if float(jnp.abs(g).max()) > 0}
    assert "reward_head" in moved and moved & {"prior_net", "prior_out"}  # TSSM, RSSM


def test_shapes_and_decode(tiny):
    model, observe, _, imagine = tiny
    images, actions, is_first = _inputs()
    post, ctx = observe(images, actions, is_first)
    prior = imagine(ctx, actions[:, :K], jax.random.key(0))
    assert post["stoch"].shape[:2] == (B, T) and prior["deter"].shape[:2] == (B, K)
    assert jax.jit(model.decode)(prior).shape == (B, K, 64, 64, 3)
    assert jax.jit(model.reward)(post).shape == (B, T)


def test_window_spanning_two_episodes_matches_second_alone(tiny):
    _, _, infer, _ = tiny
    images, actions, is_first = _inputs(first_at=3)
    post, prior = infer(images, actions, is_first)
    alone_post, alone_prior = infer(images[:, 3:], actions[:, 3:], jnp.zeros((B, T - 3), bool))
    _close(jax.tree.map(lambda x: x[:, 3:], post), alone_post)
    _close(jax.tree.map(lambda x: x[:, 3:], prior), alone_prior)


def test_future_actions_leave_past_priors_unchanged(tiny):
    _, _, infer, imagine = tiny
    images, actions, is_first = _inputs()
    _, prior = infer(images, actions, is_first)
    _, prior2 = infer(images, actions.at[:, 4:].set(0.3), is_first)
    _close(jax.tree.map(lambda x: x[:, :4], prior), jax.tree.map(lambda x: x[:, :4], prior2), 0)
    assert not np.allclose(prior["mean" if "mean" in prior else "logits"][:, 4],
                           prior2["mean" if "mean" in prior2 else "logits"][:, 4])
    _, ctx = tiny[1](images, actions, is_first)
    fut = actions[:, :K]
    a = imagine(ctx, fut, jax.random.key(5))
    b = imagine(ctx, fut.at[:, 2].set(-0.7), jax.random.key(5))
    _close(jax.tree.map(lambda x: x[:, :2], a), jax.tree.map(lambda x: x[:, :2], b), 0)


def test_context_broadcasts_across_candidates(tiny):
    _, observe, _, imagine = tiny
    images, actions, is_first = _inputs(first_at=2)
    _, ctx = observe(images, actions, is_first)
    one = jax.tree.map(lambda x: x[1:2], ctx)
    cands = jax.random.uniform(jax.random.key(3), (5, K, 4), minval=-1, maxval=1)
    many = imagine(one, cands, None)
    for j in range(5):
        single = imagine(one, cands[j:j + 1], None)
        _close(jax.tree.map(lambda x: x[j:j + 1], many), single)


@pytest.mark.parametrize("stoch,horizon", [("gaussian", 1), ("gaussian", UNROLL + 2), ("categorical", UNROLL)])
def test_tssm_cache_equals_recompute(stoch, horizon):
    """Cached imagination, unrolled (horizon <= UNROLL) or scanned, equals re-running the whole sequence."""
    cfg = load_config(CONFIGS / "tssm-tiny.yaml", [f"model.tssm.stoch={stoch}"]).model
    model = build_model(cfg, seed=2)
    images, actions, is_first = _inputs(seed=1, first_at=2)
    fut = jax.random.uniform(jax.random.key(9), (B, horizon, 4), minval=-1, maxval=1)
    key = jax.random.key(4)
    _, ctx = jax.jit(lambda i, a, f: model.observe(i, a, f))(images, actions, is_first)
    cached = jax.jit(lambda c, a, k: model.imagine(c, a, k))(ctx, fut, key)
    ref = jax.jit(lambda i, a, f, u, k: model.imagine_uncached(i, a, f, u, k))(images, actions, is_first, fut, key)
    _close(cached, ref, 1e-5)


def test_rssm_imagine_continues_observe():
    """Imagining with the observed actions from the state before the last step reproduces its prior."""
    cfg = load_config(CONFIGS / "rssm-tiny.yaml").model
    model = build_model(cfg, seed=3)
    images, actions, is_first = _inputs(seed=2)
    _, prior, _ = jax.jit(model.infer)(images, actions, is_first)
    _, ctx = jax.jit(model.observe)(images[:, :-1], actions[:, :-1], is_first[:, :-1])
    step = jax.jit(lambda c, a: model.imagine(c, a, None))(ctx, actions[:, -1:])
    _close(step["mean"][:, 0], prior["mean"][:, -1])
    _close(step["std"][:, 0], prior["std"][:, -1])


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_split_matmuls_equal_the_layer(dtype):
    """The planner's cheaper forms of a dense layer: column blocks (the Gaussian's mean without its std) and a sum
    over input parts (features without their concatenation; a part may have batch 1 against the others' B) give
    the layer's own output, in its dtypes; and the mode of a latent is its noise-free sample."""
    from worldmodel import dists, layers

    layer = layers.linear(7, 6, dtype=jnp.dtype(dtype), rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(1), (5, 7))
    want = layer(x)
    mean, std = layers.linear_blocks(layer, x, 2)
    assert mean.dtype == want.dtype == jnp.float32
    _close(jnp.concatenate([mean, std], -1), want, 1e-6)
    parts = layers.linear_on_parts(layer, (x[:1, :3], x[:, 3:]))
    whole = layer(jnp.concatenate([jnp.broadcast_to(x[:1, :3], (5, 3)), x[:, 3:]], -1))
    _close(parts, whole, 1e-2 if dtype == "bfloat16" else 1e-5)  # two float32 sums instead of one
    stats = dists.gaussian_stats((mean, std), 0.1)
    assert dists.noise(None, stats) is None
    np.testing.assert_array_equal(dists.sample(stats, None), stats["mean"])
    np.testing.assert_array_equal(dists.sample_with(stats, jnp.zeros_like(mean)), dists.sample(stats, None))
    logits = {"logits": jax.random.normal(jax.random.key(2), (5, 3, 4))}
    np.testing.assert_array_equal(dists.sample_with(logits, None), dists.sample_with(logits, jnp.zeros((5, 3, 4))))


@pytest.mark.parametrize("name", ["tssm-tiny", "rssm-tiny"])
def test_weights_cast_ahead_compute_exactly_what_the_layers_compute(name):
    """cast_to_compute_dtype (the planner's roll-out copy) stores the dense and conv weights of a bfloat16 model in
    bfloat16, leaves norms and the original model float32, and imagines and rewards bit-identically (the decoder's
    head composes two kernels before its cast, so it rounds differently)."""
    from worldmodel.layers import cast_to_compute_dtype

    cfg = load_config(CONFIGS / f"{name}.yaml", ["model.compute_dtype=bfloat16"]).model
    model = build_model(cfg, seed=1)
    copy = nnx.clone(model)
    cast_to_compute_dtype(copy)

    def kinds(m):  # (layer type, parameter dtype) pairs
        return {(type(x).__name__, str(v.dtype)) for _, x in nnx.iter_graph(m) if isinstance(x, nnx.Module)
                for v in jax.tree.leaves(nnx.state(x, nnx.Param))}

    assert ("Linear", "bfloat16") in kinds(copy) and ("Linear", "float32") not in kinds(copy)
    assert ("Linear", "bfloat16") not in kinds(model)
    assert ("LayerNorm", "bfloat16") not in kinds(copy)
    assert name != "tssm-tiny" or ("LayerNorm", "float32") in kinds(copy)
    images, actions, is_first = _inputs()
    _, ctx = jax.jit(lambda i, a, f: model.observe(i, a, f))(images, actions, is_first)

    def roll(m):
        states = m.imagine(ctx, actions[:, :K], jax.random.key(3))
        return states, m.reward(states), m.decode(states)

    (states, reward, image), want = jax.jit(lambda: roll(copy))(), jax.jit(lambda: roll(model))()
    jax.tree.map(np.testing.assert_array_equal, (states, reward), want[:2])
    _close(image, want[2], 1e-2)


def test_relu_matches_the_library_relu():
    """layers.relu (gradient from its output) gives jax.nn.relu's values and gradients, at 0 too."""
    from worldmodel import layers

    x = jnp.array([-1.5, -0.0, 0.0, 0.25, 3.0])
    for dt in (jnp.float32, jnp.bfloat16):
        xd = x.astype(dt)
        np.testing.assert_array_equal(layers.relu(xd), jax.nn.relu(xd))
        g = jax.grad(lambda v, f: jnp.sum(f(v) * jnp.arange(5.0).astype(dt)), argnums=0)
        np.testing.assert_array_equal(g(xd, layers.relu), g(xd, jax.nn.relu))


def test_elu_matches_the_library_elu():
    """layers.elu (gradient from its output) gives jax.nn.elu's values, and its gradients to rounding."""
    from worldmodel import layers

    x = jnp.array([-6.0, -1.5, -0.01, -0.0, 0.0, 0.25, 3.0])
    w = jnp.arange(7.0)
    for dt, tol in ((jnp.float32, 1e-6), (jnp.bfloat16, 1e-2)):
        xd = x.astype(dt)
        np.testing.assert_array_equal(layers.elu(xd), jax.nn.elu(xd))
        g = jax.grad(lambda v, f: jnp.sum(f(v) * w.astype(dt)), argnums=0)
        np.testing.assert_allclose(g(xd, layers.elu).astype(jnp.float32), g(xd, jax.nn.elu).astype(jnp.float32),
                                   rtol=tol, atol=tol)


def test_image_config_channels():
    img = ImageConfig(inputs=("rgb", "depth", "mask"), outputs=("mask",))
    assert (img.in_channels, img.out_channels) == (5, 1)


@pytest.mark.parametrize("name", ["tssm-tiny", "rssm-tiny"])
@pytest.mark.parametrize("activations", ["float32", "bfloat16"])
def test_bfloat16_compute_keeps_parameters_and_stays_close(name, activations):
    """Same parameters (a float32 checkpoint loads either way); bf16 outputs near float32 ones; images, rewards and
    distributions float32 out. With bfloat16 activations the TSSM's deterministic state is bfloat16 too."""
    f32 = build_model(load_config(CONFIGS / f"{name}.yaml").model, 0)
    b16 = build_model(load_config(CONFIGS / f"{name}.yaml", [
        "model.compute_dtype=bfloat16", f"model.activation_dtype={activations}"]).model, 0)
    leaves = lambda m: jax.tree.leaves(nnx.state(m, nnx.Param))  # noqa: E731
    assert all(a.dtype == jnp.float32 and np.array_equal(a, b) for a, b in zip(leaves(f32), leaves(b16)))
    images, actions, is_first = _inputs()

    def run(model):  # posterior, reconstruction and imagined rewards, one jitted program
        def f(images, actions, is_first):
            post, ctx = model.observe(images, actions, is_first)
            return post, model.decode(post), model.reward(model.imagine(ctx, actions[:, :3]))
        return jax.jit(f)(images, actions, is_first)

    (post32, rec32, rew32), (post16, rec16, rew16) = run(f32), run(b16)
    deter = jnp.bfloat16 if activations == "bfloat16" and name.startswith("tssm") else jnp.float32
    assert post16["deter"].dtype == deter
    assert rec16.dtype == rew16.dtype == post16["mean"].dtype == jnp.float32
    assert not np.array_equal(rec32, rec16)  # the bf16 path really ran
    _close(rec32, rec16, tol=0.05)
    _close(post32["deter"], np.asarray(post16["deter"], np.float32), tol=0.05)
    _close(rew32, rew16, tol=0.05)


def test_rssm_scan_unroll_gives_the_same_states():
    base = build_model(load_config(CONFIGS / "rssm-tiny.yaml").model, 0)
    unrolled = build_model(load_config(CONFIGS / "rssm-tiny.yaml", ["model.rssm.unroll=4"]).model, 0)
    images, actions, is_first = _inputs(first_at=5)
    a, _, _ = base.infer(images, actions, is_first)
    b, _, _ = unrolled.infer(images, actions, is_first)
    _close(a["deter"], b["deter"], tol=1e-6)


@pytest.mark.parametrize("name", ["tssm", "rssm"])
def test_conv_forms_equal_the_library_layers(name):
    """The im2col convolutions of the CPU backend and the sub-pixel transposed ones (every backend) compute what
    nnx.Conv / ConvTranspose do."""
    from worldmodel import layers

    cfg = load_config(CONFIGS / f"{name}.yaml").model
    rngs = nnx.Rngs(0)  # the full-size encoder and decoder alone: the layers whose forms are compared
    encoder = layers.ConvEncoder(cfg.image.in_channels, cfg.encoder, rngs=rngs)
    decoder = layers.ConvDecoder(cfg.feature_dim, cfg.image.out_channels, cfg.decoder, rngs=rngs)
    x = jax.random.uniform(jax.random.key(0), (2, 64, 64, 3)) - 0.5
    # each form jitted as one program: op by op, the many small slices would each compile on their own
    conv = jax.jit(lambda layer, x, cpu: layers.conv(layer, x, cfg.encoder.stride, cpu=cpu), static_argnums=2)
    deconv = jax.jit(lambda layer, y, library: layers.conv_transpose(layer, y, cfg.decoder.stride, library),
                     static_argnums=2)
    for layer in encoder.convs:
        a, b = conv(layer, x, True), conv(layer, x, False)
        _close(a, b, tol=1e-4)
        x = jax.nn.relu(b)
    y = decoder.dense(jax.random.normal(jax.random.key(1), (2, cfg.feature_dim)))[:, None, None, :]
    for layer in decoder.deconvs:
        a, b = deconv(layer, y, False), deconv(layer, y, True)
        assert a.shape == b.shape
        _close(a, b, tol=1e-4)
        y = jax.nn.elu(b)
    assert y.shape == (2, 64, 64, 3)


@pytest.mark.parametrize("k, h, w, c", [(6, 5, 4, 3), (6, 5, 4, 16), (5, 3, 2, 4), (5, 1, 1, 3)])
def test_transposed_conv_forms_have_the_library_gradients(k, h, w, c):
    """The col2im form's hand-written gradient equals the library layer's (also on a 1x1 input)."""
    from worldmodel import layers

    layer = nnx.ConvTranspose(8, c, (k, k), strides=(2, 2), padding="VALID", rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(0), (2, h, w, 8))
    w = jax.random.normal(jax.random.key(1), (2, 2 * (h - 1) + k, 2 * (w - 1) + k, c))

    def grads(**kw):
        def f(params, x):
            return jnp.sum(w * layers.conv_transpose(nnx.merge(graphdef, params), x, 2, **kw) ** 2)

        graphdef, params = nnx.split(layer)
        return jax.jit(jax.grad(f, argnums=(0, 1)))(params, x)

    got, want = grads(library=False), grads(library=True)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        _close(a, b, tol=1e-4)


@pytest.mark.parametrize("name", ["tssm", "rssm"])
def test_decoder_head_is_the_dense_layer_then_the_first_deconv(name):
    """The decoder's composed head computes the dense layer followed by the library's first transposed conv:
    same outputs, and the same gradients for both layers' parameters and the input features."""
    from worldmodel import layers

    cfg = load_config(CONFIGS / f"{name}.yaml").model
    decoder = layers.ConvDecoder(cfg.feature_dim, cfg.image.out_channels, cfg.decoder, rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(decoder)
    x = jax.random.normal(jax.random.key(0), (3, cfg.feature_dim))
    w = jax.random.normal(jax.random.key(1), (3, cfg.decoder.kernels[0], cfg.decoder.kernels[0],
                                              cfg.decoder.channels[0]))

    def loss(params, x, composed):
        d = nnx.merge(graphdef, params)
        y = d.head(x) if composed else d.deconvs[0](d.dense(x)[:, None, None, :])
        return jnp.sum(w * y ** 2), y

    got, want = (jax.jit(jax.grad(loss, argnums=(0, 1), has_aux=True), static_argnums=2)(params, x, c)
                 for c in (True, False))
    _close(got[1], want[1], tol=1e-4)
    for a, b in zip(jax.tree.leaves(got[0]), jax.tree.leaves(want[0])):
        _close(a, b, tol=1e-4)
    assert float(jnp.abs(got[0][1]).max()) > 0  # the features' gradient is compared, not zero on both sides


def test_cpu_decoder_in_pieces_equals_the_whole_batch(monkeypatch):
    """On the CPU the decoder runs CPU_FRAMES_PER_PIECE frames at a time (padding the last piece): same outputs
    and gradients as one pass over all frames."""
    from worldmodel import layers

    model = build_model(load_config(CONFIGS / "rssm-tiny.yaml").model, 0)
    graphdef, params = nnx.split(model)
    feats = jax.random.normal(jax.random.key(0), (2, 7, model.cfg.feature_dim))

    def run(params):  # jitted anew on each call: the piece size is read when tracing
        def f(params):
            out = nnx.merge(graphdef, params).decoder(feats)
            return out, jax.grad(lambda p: jnp.sum(nnx.merge(graphdef, p).decoder(feats) ** 2))(params)
        return jax.jit(f)(params)

    whole = run(params)
    monkeypatch.setattr(layers, "CPU_FRAMES_PER_PIECE", 3)  # 14 frames: 5 pieces, the last one padded
    _close(run(params), whole, tol=1e-4)
