"""What ``unidex-bench reproduce`` writes about time: the plan (``plan.md``, every job's projected cost,
written before the first job runs), its revisions when a scale gains jobs, and the costs (``costs.md``,
each finished job's measured wall time against its projection, and the paper scale projected from them)."""

from __future__ import annotations

from unidex_bench.reproduction.jobs import Job, now
from unidex_bench.reproduction.scales import RATES


def hours(seconds: float) -> str:
    if seconds >= 100 * 3600:
        return f"{seconds / 3600:,.0f} h"
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def _config_line(job: Job) -> str:
    i = job.inputs
    if job.stage in ("specialists", "multitask"):
        r = i["recipe"]
        return (f"{r['updates']} updates x {r['num_envs']} envs x {r['rollout_steps']} steps, lr {r['lr']:g}"
                f"{' (linear)' if r.get('lr_schedule') == 'linear' else ''}, {r['sim_backend']}; select on "
                f"{i['selection_trials']} training-seed trials per object")
    if job.stage == "demonstrations":
        return f"{i['per_object']} verified (5 verification rollouts), at most {i['max_candidates']} candidates"
    if job.stage == "baselines":
        t = i["config"]["train"]
        return f"{i['config']['name']} ({i['config']['scale']}): {t['steps']} steps x batch {t['batch_size']}, seed {t['seed']}"
    if job.stage == "evaluation":
        return f"{len(i['objects'])} objects x {i['seeds']} seed(s) x {i['trials']} trials"
    return ""


def _share(pipe, job: Job) -> float:
    """A job's part of the plan's wall time: the demonstrations stage runs ``workers`` objects at a time."""
    return job.projected_s / (pipe.scale.workers if job.stage == "demonstrations" else 1)


def format_plan(pipe, jobs: list[Job]) -> str:
    """Every stage and job with its configuration and projected cost (single-process stages add up;
    the demonstrations stage runs ``workers`` objects at a time)."""
    s = pipe.scale
    lines = [f"# Reproduction plan: scale {s.name}", "", *[f"- {n}" for n in s.notes], "",
             f"Projected from {pipe.rates_source}.", "",
             "| stage | job | configuration | projected | status |", "|---|---|---|---|---|"]
    total, by_stage = 0.0, {}
    for j in jobs:
        share = _share(pipe, j)
        by_stage[j.stage] = by_stage.get(j.stage, 0.0) + share
        total += share
        status = "done" if pipe.is_done(j) else (f"after {j.waits_for}" if j.waits_for else "to run")
        lines.append(f"| {j.stage} | {j.name} | {_config_line(j)} | {hours(j.projected_s)} | {status} |")
    lines += ["", "| stage | projected |", "|---|---|"]
    lines += [f"| {k} | {hours(v)} |" for k, v in by_stage.items()]
    lines += [f"| **total** | **{hours(total)}** |", ""]
    if s.name == "paper":
        lines += [_paper_gpu_note(pipe), ""]
    from unidex_bench.reproduction.tables import preregistration

    lines += preregistration(s)
    return "\n".join(lines)


def _paper_gpu_note(pipe) -> str:
    from unidex_bench.reproduction.scales import PAPER_GPU_SPECIALISTS_AND_COLLECTION_H

    measured = pipe.rates != RATES
    return ((f"These are the paper's sizes at {pipe.rates_source}. " if measured else
             "These are the paper's sizes at this repository's 2-core CPU rates, which no GPU run has replaced: "
             "physx_cuda and the zoo on a GPU have not been measured here. Measure the rates on the GPU machine "
             "(`python benchmarks/measure_rates.py --scale paper --out rates.json`) and project with "
             "`unidex-bench reproduce --scale paper --dry-run --rates rates.json`. ") +
            f"The paper reports about {PAPER_GPU_SPECIALISTS_AND_COLLECTION_H:.0f} h on one RTX 5090 for the ten "
            "specialists and their rollouts together.")


def format_revision(pipe, added: list[Job]) -> str:
    """Jobs added to the scale after its plan was written, and what they add to the budget."""
    lines = [f"## Revision {now()[:10]}: {len(added)} jobs added after the plan was written", "",
             "| stage | job | configuration | projected |", "|---|---|---|---|"]
    lines += [f"| {j.stage} | {j.name} | {_config_line(j)} | {hours(j.projected_s)} |" for j in added]
    extra = sum(_share(pipe, j) for j in added)
    total = sum(_share(pipe, j) for j in pipe.plan())
    lines += ["", f"They add {hours(extra)}; the whole plan is now {hours(total)} (before early stopping).", ""]
    return "\n".join(lines)


def format_costs(pipe) -> str:
    """The budget against what each finished job cost, and from it the paper scale's cost."""
    lines = [f"# Reproduction costs: scale {pipe.scale.name}", "", "| stage | job | projected | measured | ratio |",
             "|---|---|---|---|---|"]
    measured, projected, floors = {}, {}, False
    for m in pipe.finished_manifests():
        # a run stopped by a signal that left no time behind (before `reproduce` caught SIGTERM) recorded
        # less than it cost: the training's own clock, kept across resumes, bounds it from below
        wall, floor = _measured_wall(m)
        floors |= floor
        ratio = f"{wall / m['projected_s']:.2f}" if m.get("projected_s") else "-"
        lines.append(f"| {m['stage']} | {m['job']} | {hours(m['projected_s'])} | {'>= ' if floor else ''}{hours(wall)} | "
                     f"{'>= ' if floor else ''}{ratio} |")
        measured[m["stage"]] = measured.get(m["stage"], 0.0) + wall
        projected[m["stage"]] = projected.get(m["stage"], 0.0) + m["projected_s"]
    if floors:
        lines += ["", "`>=`: the job's recorded wall time was less than its training's own clock (a part of it was stopped "
                  "by a signal that did not record its time); the training clock is shown, a lower bound."]
    if pipe.scale.name != "paper" and measured:
        lines += ["", *_paper_projection(pipe, measured, projected)]
    return "\n".join(lines) + "\n"


def _measured_wall(manifest: dict) -> tuple[float, bool]:
    """A finished job's wall seconds, and whether they are a lower bound (its training clock)."""
    wall, train = manifest["wall_s"], (manifest.get("outputs") or {}).get("train_wall_s") or 0.0
    return (train, True) if train > wall else (wall, False)


def _paper_projection(pipe, measured: dict, projected: dict) -> list[str]:
    """The paper scale's plan at the same rates, each stage corrected by what this scale's finished jobs
    measured against their projection (stages with none finished: uncorrected)."""
    from unidex_bench.reproduction.scales import get_scale

    paper = type(pipe)(get_scale("paper"), pipe.out / "paper-projection-not-written", rates=pipe.rates,
                       rates_source=pipe.rates_source)
    by_stage: dict[str, float] = {}
    for j in paper.plan():
        by_stage[j.stage] = by_stage.get(j.stage, 0.0) + _share(paper, j)
    lines = ["## The paper scale from these costs", "",
             "`--scale paper`'s jobs at the same rates, times the measured / projected ratio of this scale's finished "
             "jobs in that stage (1 where none has finished).", "",
             "| stage | measured / projected here | paper scale at these rates |", "|---|---|---|"]
    total = 0.0
    for stage, seconds in by_stage.items():
        ratio = measured[stage] / projected[stage] if projected.get(stage) else None
        cost = seconds * (ratio if ratio else 1.0)
        total += cost
        lines.append(f"| {stage} | {'-' if ratio is None else f'{ratio:.2f}'} | {hours(cost)} |")
    lines += [f"| **total** | | **{hours(total)}** |", "", _paper_gpu_note(paper)]
    return lines
