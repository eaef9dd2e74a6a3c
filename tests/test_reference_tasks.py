import gymnasium as gym
import numpy as np
import pytest
import torch

from unidex_bench.cli import main as cli_main
from unidex_bench.evaluation.stats import wilson_interval
from unidex_bench.references.reference import HOIReference
from unidex_bench.references.synthesize import synthesize_reference


def test_reference_replay_lifts_the_soup_can():
    """The zero residual replays the mapped reference: a seeded episode lifts and holds the can (on
    scripted-v1's robot grasps; the default set's human grasps often fail, by design)."""
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state",
                   control_mode="pd_wrist_fingertip_residual", reconfiguration_freq=1, reference="scripted-v1")
    env.reset(seed=1_000_000)
    ctrl = env.unwrapped.agent.controller
    success = False
    for t in range(200):
        reference = env.unwrapped.reference_targets().clone()
        _, _, _, _, info = env.step(torch.zeros(18))
        if t < 3:
            assert torch.allclose(ctrl.last_target, reference, atol=1e-5)  # zero residual = the reference
        success |= bool(info["success"][0])
    assert success
    env.close()


def test_residual_moves_the_target_within_its_bounds():
    env = gym.make("UniDexGraspLift-005_tomato_soup_can-v1", obs_mode="state", control_mode="pd_wrist_fingertip_residual")
    env.reset(seed=0)
    u = env.unwrapped
    up = torch.zeros(18)
    up[2] = 1.0  # push the wrist up, saturated
    for _ in range(40):
        reference = u.reference_targets().clone()
        env.step(up)
    offset = u.agent.controller.last_target[0, 2] - reference[0, 2]
    assert offset == pytest.approx(0.1, abs=1e-5)  # clipped at the paper's +-0.1 m
    env.close()


def test_reference_argument(tmp_path):
    ref = synthesize_reference("004_sugar_box", 3)
    path = ref.save(tmp_path / "box")
    for given in (ref, path, tmp_path, [path]):
        env = gym.make("UniDexGraspLift-004_sugar_box-v1", obs_mode="state", reference=given)
        env.reset(seed=5)
        assert env.unwrapped.ref_index.item() == 0
        first = env.unwrapped.reference_targets()[0]
        assert torch.isfinite(first).all()
        env.close()
    with pytest.raises(ValueError, match="no reference for object '005_tomato_soup_can'"):
        gym.make("UniDexGraspLift-005_tomato_soup_can-v1", reference=ref)


def test_default_references_are_drawn_from_the_seed():
    env = gym.make("UniDexGraspLift-025_mug-v1", obs_mode="state")
    picks = []
    for seed in range(12):
        env.reset(seed=seed)
        picks.append(env.unwrapped.ref_index.item())
    again = []
    for seed in range(12):
        env.reset(seed=seed)
        again.append(env.unwrapped.ref_index.item())
    assert picks == again and len(set(picks)) > 1
    env.close()


def test_wilson_interval_hand_computed():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


def test_the_paired_tests_power_holm_and_difference_interval_against_hand_and_brute_force():
    from itertools import product

    from scipy.stats import binom

    from unidex_bench.evaluation.stats import (holm_adjusted, paired_difference_interval, paired_exact_power,
                                               paired_exact_test, pairs_for_power)

    def brute(p_only_a, p_only_b, n):  # every outcome of n pairs, tested with the test itself
        total = 0.0
        for d, k in product(range(n + 1), repeat=2):
            if k <= d and k > d - k and paired_exact_test(k, d - k) < 0.05:
                total += binom.pmf(d, n, p_only_a + p_only_b) * binom.pmf(k, d, p_only_a / (p_only_a + p_only_b))
        return total

    for p_only_a, p_only_b, n in ((0.3, 0.1, 40), (0.25, 0.2, 60), (0.2, 0.2, 30)):
        assert paired_exact_power(p_only_a, p_only_b, n) == pytest.approx(brute(p_only_a, p_only_b, n), abs=1e-12)
    n = pairs_for_power(0.683, 0.555)  # the paper's PCD+Contact against PCD Only, independent given the trial
    psi = 0.683 * 0.445 + 0.555 * 0.317
    split = ((psi + 0.128) / 2, (psi - 0.128) / 2)
    assert paired_exact_power(*split, n) >= 0.8 > paired_exact_power(*split, n - 1)
    # the fewest: no smaller n reaches 80% (the exact power is not monotone, so every n is checked)
    for rate_a, rate_b in ((0.943, 0.683), (0.9, 0.6)):
        fewest, psi = pairs_for_power(rate_a, rate_b), rate_a * (1 - rate_b) + rate_b * (1 - rate_a)
        gap = rate_a - rate_b
        powers = [paired_exact_power((psi + gap) / 2, (psi - gap) / 2, m) for m in range(1, fewest + 1)]
        assert powers[-1] >= 0.8 and max(powers[:-1]) < 0.8
    assert pairs_for_power(0.683, 0.555, discordance=0.2) < n  # policies that fail on the same trials need fewer
    with pytest.raises(ValueError, match="A must be ahead"):
        pairs_for_power(0.5, 0.6)
    assert holm_adjusted([0.01, 0.04, 0.03, 0.2]) == pytest.approx([0.04, 0.09, 0.09, 0.2])
    assert holm_adjusted([]) == []
    lo, hi = paired_difference_interval(30, 10, 200)  # (31 - 11) / 202 +- 1.96 sqrt((42 / 202 - (20 / 202)^2) / 202)
    half = 1.959963984540054 * ((42 / 202 - (20 / 202) ** 2) / 202) ** 0.5
    assert (lo, hi) == pytest.approx((20 / 202 - half, 20 / 202 + half))
    with pytest.raises(ValueError, match="discordant pairs"):
        paired_difference_interval(150, 60, 200)


def test_references_build_cli(tmp_path):
    assert cli_main(["references", "build", "--out", str(tmp_path), "--objects", "025_mug"]) == 0
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == [f"025_mug_{i}.{ext}" for i in range(5) for ext in ("json", "npz")] + ["reference_set.json"]
    assert HOIReference.load(tmp_path / "025_mug_2").provenance["index"] == 2


def test_training_augmentation_jitters_the_aligned_reference():
    plain = gym.make("UniDexGraspLift-025_mug-v1", obs_mode="state")
    aug = gym.make("UniDexGraspLift-025_mug-v1", obs_mode="state", augment_references=True)
    plain.reset(seed=3)
    aug.reset(seed=3)
    a, b = plain.unwrapped.ref_actions[0], aug.unwrapped.ref_actions[0]
    assert plain.unwrapped.ref_index.item() == aug.unwrapped.ref_index.item()
    shift = (a[:, :2] - b[:, :2]).norm(dim=-1)
    assert 0 < shift.max() < 0.1 and torch.allclose(a[:, 9:], b[:, 9:], atol=1e-5)
    plain.close()
    aug.close()
