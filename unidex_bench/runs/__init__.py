"""Runs: what every job that writes results shares, below the jobs themselves.

``records``: a run's per-trial records (``<run>.jsonl``, appended, fsynced, resumable), the identity they
are keyed by (``<run>.identity.json``: resuming under another identity is refused, naming the
differences) and the trial-key secret kept beside them. ``identity``: the one builder of those identities
(an evaluation's with its policy's, a hardware session's). ``run_dir``: a training run's directory, what a
resume must share with the run it continues, and this run's time budget. ``logs``: training logs through
TorchRL's logger (CSV by default), trimmed on resume and read back as a table. Evaluation, the specialists'
and the baselines' training, the reproduction and the hardware protocol all write through these; the
leaderboards only read what they wrote.
"""
