"""Config validation, presets and CLI overrides (style.md §8: validated once, clear errors)."""

import dataclasses

import pytest

from qrainbow_jax.config import (
    PRESETS,
    LearnerConfig,
    MixerConfig,
    NetworkConfig,
    ReplayConfig,
    preset,
    robot_gamma,
    upgrade_stored,
    with_overrides,
    with_values,
)


def test_defaults_are_qrainbow_robot():
    cfg = LearnerConfig()
    assert cfg.mixer.kind == "qatten" and cfg.double_q and cfg.dueling and cfg.replay.per
    assert cfg.async_macro and cfg.discount_mode == "duration"
    assert cfg.mixer.n_heads == 4 and cfg.mixer.embed_dim == 32 and cfg.mixer.hypernet_embed == 64
    assert cfg.mixer.weighted_head and cfg.mixer.state_bias
    assert cfg.mixer.attend_reg_coef == 0.01 and cfg.mixer.head_init == "sum"
    assert (cfg.replay.alpha, cfg.replay.beta0, cfg.replay.eps) == (0.5, 0.4, 1e-6)
    assert cfg.replay.batch_size == 32 and cfg.replay.capacity == 10_000
    assert (cfg.optimiser, cfg.lr, cfg.adam_eps, cfg.grad_clip) == ("adam", 5e-4, 1.5e-4, 10.0)
    assert (cfg.momentum, cfg.weight_decay) == (0.0, 0.0)
    assert cfg.gamma == robot_gamma("duration") == 0.967
    assert cfg.tau == 1.0 and cfg.target_period == 250 and cfg.forward_conv == "xla"
    assert not cfg.bootstrap_on_truncation and cfg.loss == "mse"
    assert cfg.multistep == "none" and cfg.distributional == "off" and not cfg.noisy


def test_frozen():
    cfg = LearnerConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    "make, words",
    [
        (lambda: MixerConfig(kind="qtran"), ["MixerConfig.kind", "'qtran'", "qatten", "vdn"]),
        (lambda: LearnerConfig(lr=-1e-3), ["LearnerConfig.lr", "-0.001", "(0.0, inf]"]),
        (lambda: ReplayConfig(alpha=1.5), ["ReplayConfig.alpha", "1.5", "[0.0, 1.0]"]),
        (lambda: ReplayConfig(beta0=-0.1), ["ReplayConfig.beta0", "[0.0, 1.0]"]),
        (lambda: LearnerConfig(gamma=1.2), ["LearnerConfig.gamma", "[0.0, 1.0]"]),
        (lambda: LearnerConfig(multistep="td"), ["LearnerConfig.multistep", "nstep"]),
        (lambda: LearnerConfig(distributional="c51"), ["distributional", "qr"]),
        (lambda: LearnerConfig(discount_mode="x"), ["discount_mode", "per_decision"]),
        (lambda: LearnerConfig(loss="l1"), ["LearnerConfig.loss", "huber"]),
        (lambda: LearnerConfig(optimiser="rmsprop"), ["optimiser", "adam", "sgd"]),
        (lambda: LearnerConfig(target_period=0), ["target_period", "integer"]),
        (lambda: LearnerConfig(tau=0.0), ["tau", "(0.0, 1.0]"]),
        (lambda: LearnerConfig(n_steps=0), ["n_steps"]),
        (lambda: LearnerConfig(double_q="yes"), ["double_q", "bool"]),
        (lambda: LearnerConfig(grad_clip=0.0), ["grad_clip"]),
        (lambda: LearnerConfig(momentum=1.0), ["momentum", "1.0)"]),
        (lambda: NetworkConfig(agent="cnn"), ["NetworkConfig.agent", "qmap"]),
        (lambda: ReplayConfig(capacity=8, batch_size=32), ["batch_size", "capacity"]),
        (lambda: MixerConfig(attend_reg_coef=-1.0), ["attend_reg_coef"]),
        (lambda: MixerConfig(head_init="ones"), ["head_init", "'ones'", "'sum'", "'plain'"]),
        (lambda: LearnerConfig(forward_conv="gpu"), ["forward_conv", "'gpu'", "'xla'", "'matmul'"]),
    ],
)
def test_bad_values_name_field_value_and_range(make, words):
    with pytest.raises(ValueError) as e:
        make()
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_presets():
    assert set(PRESETS) >= {"qrainbow", "qatten", "qmix", "vdn", "iql", "iql_sim"}
    q = preset("qrainbow")
    assert q.mixer.kind == "qatten" and q.double_q and q.dueling and q.replay.per and q.async_macro
    for name, kind in [("qatten", "qatten"), ("qmix", "qmix"), ("vdn", "vdn"), ("iql", "none")]:
        c = preset(name)
        assert c.mixer.kind == kind and not c.dueling and not c.replay.per and c.double_q
    sim = preset("iql_sim")
    assert sim.mixer.kind == "none" and sim.double_q and not sim.replay.per and not sim.dueling
    assert (sim.optimiser, sim.lr, sim.momentum, sim.weight_decay) == ("sgd", 0.01, 0.9, 1e-4)
    assert (sim.loss, sim.grad_clip, sim.discount_mode, sim.gamma) == (
        "huber",
        100.0,
        "per_decision",
        0.85,
    )
    assert (sim.iql_reward, sim.iql_transitions, sim.target_period) == ("agent", "own", 250)
    smac = preset("qrainbow", task="smac")
    assert not smac.async_macro and smac.optimiser == "adam" and smac.lr == 1e-3
    assert smac.adam_eps == 1e-8 and smac.target_period == 200
    assert smac.gamma == 0.99 and smac.grad_clip == 10.0 and smac.network.agent == "gru"
    assert smac.bootstrap_on_truncation and smac.replay.batch_size == 128
    assert smac.mixer.head_init == "plain"


def test_preset_errors_and_overrides():
    with pytest.raises(ValueError, match=r"unknown preset 'rainbow'.*qrainbow.*iql_sim"):
        preset("rainbow")
    with pytest.raises(ValueError, match="preset.task"):
        preset("qmix", task="atari")
    c = preset("qrainbow", mixer__kind="vdn", per=False, lr=0.5, n_quantiles=8)
    assert c.mixer.kind == "vdn" and not c.replay.per and c.lr == 0.5 and c.n_quantiles == 8
    with pytest.raises(ValueError, match="unknown config field 'learning_rate'"):
        preset("qmix", learning_rate=1.0)
    with pytest.raises(ValueError, match="ReplayConfig.alpha"):
        preset("qmix", alpha=2.0)


def test_with_overrides_parses_types():
    cfg = with_overrides(
        preset("qrainbow"),
        "mixer.kind=qmix",
        "lr=1e-3",
        "per=off",
        "double_q=false",
        "target_period=500",
        "multistep=nstep",
        "n_steps=5",
        "network.trunk_channels=8,16",
        "replay.alpha=0.6",
    )
    assert cfg.mixer.kind == "qmix" and cfg.lr == 1e-3 and not cfg.replay.per and not cfg.double_q
    assert cfg.target_period == 500 and cfg.multistep == "nstep" and cfg.n_steps == 5
    assert cfg.network.trunk_channels == (8, 16) and cfg.replay.alpha == 0.6
    with pytest.raises(ValueError, match="key=value"):
        with_overrides(cfg, "lr")
    with pytest.raises(ValueError, match="bool"):
        with_overrides(cfg, "dueling=maybe")
    with pytest.raises(ValueError, match="unknown field 'mixer.heads'"):
        with_overrides(cfg, "mixer.heads=2")
    with pytest.raises(ValueError, match="MixerConfig.kind"):
        with_overrides(cfg, "mixer.kind=qtran")


@pytest.mark.parametrize(
    "key",
    ["target_update", "mixer.nonlinear", "mask_dead", "qmix_embed_dim", "dueling_mean_over"],
)
def test_removed_fields_get_a_clear_error(key):
    with pytest.raises(ValueError) as e:
        with_values(LearnerConfig(), {key: 1})
    assert "was removed" in str(e.value) and key.split(".")[-1] in str(e.value)


def test_stored_configurations_are_read_without_the_removed_fields():
    stored = dataclasses.asdict(LearnerConfig())
    stored["target_update"] = "hard"
    stored["forward_conv"] = "auto"
    stored["mixer"]["nonlinear"] = False
    stored["network"]["dueling_mean_over"] = "all"
    upgraded, notes = upgrade_stored(stored)
    assert upgraded == dataclasses.asdict(LearnerConfig())
    assert notes == [
        "network.dueling_mean_over (removed)",
        "mixer.nonlinear (removed)",
        "target_update (removed)",
        "forward_conv 'auto' = 'xla'",
    ]
