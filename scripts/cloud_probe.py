"""What a point-cloud generalist's cloud token says about the scene: linear probes (ridge regression) from
the PointNet++ token to the object's place, the wrist's place and the object's place relative to the
wrist, on the stored observations of the checkpoint's demonstrations, at a few steps of the episode.
Seconds to minutes: no simulation, training data only (the checkpoint's own train/validation split).

The probe is fit on training trajectories (its ridge strength chosen on a held-out quarter of them) and
scored on the validation trajectories, for the trained encoder and for the same architecture at its
random initialization (what the cloud's geometry gives with no training). A token that places the object
to a centimetre or two rules out "the encoder cannot see where the object is" as the reason a policy
fails at large placement offsets; a token that places the wrist far better than the object says the
cloud speaks mostly of the robot itself.

    .venv/bin/python scripts/cloud_probe.py --data outputs/scaling/cpu/dataset \\
        --policy outputs/scaling/cpu/runs/act_pcd_contact_200per_object --out outputs/cloud_probe

Writes ``<out>/cloud_probe.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

STEPS = (0, 25, 50, 80)
RIDGE_STRENGTHS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
WRIST_POS_IN_PROPRIO = slice(23, 26)  # proprio = hand qpos 16, arm qpos 7, wrist pose 7, tips 12


def _frames(ds, indices, steps) -> dict[int, dict[str, np.ndarray]]:
    out = {t: dict(pcd=[], object_pose=[], proprio=[]) for t in steps}
    for i in indices:
        a = ds._load(int(i), ("actions", "pcd", "object_pose", "proprio"))
        for t in steps:
            at = min(t, len(a["actions"]) - 1)
            for k in out[t]:
                out[t][k].append(a[k][at])
    return {t: {k: np.stack(v) for k, v in d.items()} for t, d in out.items()}


@torch.no_grad()
def _tokens(net, pcd: np.ndarray, batch: int = 64) -> np.ndarray:
    return np.concatenate([net.pointnet(net.point_cloud(torch.as_tensor(pcd[s:s + batch]))).float().numpy()
                           for s in range(0, len(pcd), batch)])


def _targets(frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    obj, wrist = frames["object_pose"][:, :2], frames["proprio"][:, WRIST_POS_IN_PROPRIO]
    return dict(object_xy=obj, wrist_xyz=wrist, object_from_wrist_xy=obj - wrist[:, :2])


def ridge_probe(x_fit, y_fit, x_hold, y_hold, x_test, y_test) -> dict:
    """Standardize on the fit set, choose the strength on the held-out set, refit on both, score on test:
    median and 90th percentile of the Euclidean error (m)."""
    def design(x, mu, sd):
        return np.c_[(x - mu) / sd, np.ones(len(x))]

    def fit(x, y, lam):
        mu, sd = x.mean(0), x.std(0) + 1e-6
        a = design(x, mu, sd)
        reg = lam * len(a) * np.eye(a.shape[1])
        reg[-1, -1] = 0.0  # the intercept is not shrunk
        return mu, sd, np.linalg.solve(a.T @ a + reg, a.T @ y)

    def errors(model, x, y):
        mu, sd, w = model
        return np.linalg.norm(design(x, mu, sd) @ w - y, axis=1)

    lam = min(RIDGE_STRENGTHS, key=lambda s: float(np.median(errors(fit(x_fit, y_fit, s), x_hold, y_hold))))
    e = errors(fit(np.r_[x_fit, x_hold], np.r_[y_fit, y_hold], lam), x_test, y_test)
    return dict(median_cm=round(100 * float(np.median(e)), 2), p90_cm=round(100 * float(np.percentile(e, 90)), 2),
                ridge=lam)


def measure(policy_dir: Path, data: Path, steps=STEPS, max_train: int = 600, seed: int = 0) -> dict:
    from unidex_bench.baselines.act.modeling_act import ACTModel
    from unidex_bench.baselines.dataset import DemonstrationDataset
    from unidex_bench.evaluation.submission import load_policy
    from unidex_bench.paths import repository_relative

    policy = load_policy(str(policy_dir))
    if not getattr(policy.net.cfg, "use_pcd", False):
        raise ValueError(f"{policy_dir}: {policy.name} has no point-cloud encoder to probe; pass a PCD checkpoint")
    train = policy.provenance["training"]["config"]["train"]
    split = dict(obs_keys=("pcd", "proprio", "object_pose"), val_fraction=train["val_fraction"],
                 per_object=train.get("per_object"), normalize=False)
    train_ds, val_ds = DemonstrationDataset(data, "train", **split), DemonstrationDataset(data, "val", **split)
    order = np.random.default_rng(seed).permutation(len(train_ds.trajectories))[:max_train]
    n_hold = len(order) // 4
    fit_f, hold_f = _frames(train_ds, order[n_hold:], steps), _frames(train_ds, order[:n_hold], steps)
    test_f = _frames(val_ds, range(len(val_ds.trajectories)), steps)
    torch.manual_seed(seed)
    encoders = dict(trained=policy.net.eval(), random_init=ACTModel(policy.net.cfg).eval())
    rows = []
    for t in steps:
        ys = [_targets(f[t]) for f in (fit_f, hold_f, test_f)]
        row = dict(step=t, spread_cm={k: round(100 * float(np.median(np.linalg.norm(ys[2][k] - ys[0][k].mean(0), axis=1))), 2)
                                      for k in ys[0]})
        for name, net in encoders.items():
            xs = [_tokens(net, f[t]["pcd"]) for f in (fit_f, hold_f, test_f)]
            row[name] = {k: ridge_probe(xs[0], ys[0][k], xs[1], ys[1][k], xs[2], ys[2][k]) for k in ys[0]}
        rows.append(row)
    return dict(policy=repository_relative(str(Path(policy_dir).resolve())), fit_trajectories=len(order) - n_hold,
                held_out=n_hold, test_trajectories=len(val_ds.trajectories), rows=rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="the demonstrations the checkpoint trained on")
    ap.add_argument("--policy", type=Path, required=True, help="a point-cloud checkpoint folder")
    ap.add_argument("--max-train", type=int, default=600, help="training trajectories the probe is fit on")
    ap.add_argument("--out", type=Path, default=Path("outputs/cloud_probe"))
    args = ap.parse_args()
    from unidex_bench.paths import atomic_write_text, repository_relative

    result = measure(args.policy, args.data, max_train=args.max_train)
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "cloud_probe.json", json.dumps(
        dict(data=repository_relative(str(args.data.resolve())), **result), indent=1))
    targets = list(result["rows"][0]["spread_cm"])
    lines = ["# Linear probes of the cloud token (validation demonstrations)", "",
             f"`{result['policy']}`: ridge fit on {result['fit_trajectories']} training trajectories (strength chosen on "
             f"{result['held_out']} more), scored on {result['test_trajectories']} validation trajectories. Median error, cm "
             "(90th percentile); spread = the median distance of the target from its training mean.", "",
             "| step | target | spread | trained | random init |", "|---|---|---|---|---|"]
    for row in result["rows"]:
        for k in targets:
            tr, ri = row["trained"][k], row["random_init"][k]
            lines.append(f"| {row['step']} | {k} | {row['spread_cm'][k]} | {tr['median_cm']} ({tr['p90_cm']}) | "
                         f"{ri['median_cm']} ({ri['p90_cm']}) |")
    atomic_write_text(args.out / "cloud_probe.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
