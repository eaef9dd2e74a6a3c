"""The main job's grasp episode: a default reference replayed, then corrected by the published specialist."""

from unidex_bench.demo import DEMO_SEED, SHIPPED_SPECIALIST, run_grasp_demo
from unidex_bench.evaluation.submission import load_policy


def test_the_demo_replays_a_default_reference_that_fails_and_the_specialist_lifts_it(tmp_path):
    replay = run_grasp_demo(tmp_path, seed=DEMO_SEED, render=False)
    corrected = run_grasp_demo(tmp_path, seed=DEMO_SEED, render=False, policy=load_policy(str(SHIPPED_SPECIALIST)),
                               label="the published residual specialist")
    assert [r["phase"] for r in replay] == [r["phase"] for r in corrected] == ["reach", "approach", "close", "lift", "hold"]
    # the demo seed's mapped human reference does not lift the soup can; the residual specialist does
    assert not replay[-1]["success"] and corrected[-1]["success"]
