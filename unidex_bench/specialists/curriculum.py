"""A curriculum over each object's references from training's own outcomes: one rule for every object in
place of hand-set reference weights.

The specialists' notes found one reference per object that PPO rarely corrects (the drill's reference 2,
the bleach cleanser's reference 4) while drawing every reference equally often; the bleach cleanser
needed weights set by hand from reference replay's failures. Here the training episodes that finish in
an update move a running success rate of their (object, reference) by ``rate`` towards their mean (the
first episodes of a reference set it), and the next episodes draw each reference in proportion to
``floor + (1 - floor) * (1 - success)``: references that training fails on are drawn up to
``1 / floor`` times as often as those it solves, and none stops being drawn. A reference not yet seen
finishing weighs 1, the most, so every reference is tried early. Scoring levels by what training does
on them and drawing the weak ones more often is the idea of Prioritized Level Replay (Jiang, Grefenstette
and Rocktaeschel, 2021), with the success rate as the score; it is a few lines on top of the task's
reference weights, so it is written here rather than taken from a library.

Evaluations never see it: they draw references uniformly from the episode seed.
"""

from __future__ import annotations


class ReferenceCurriculum:
    """``sizes``: object id -> how many references its set holds; ``floor`` in (0, 1]: a solved
    reference's weight relative to an unsolved one's; ``rate``: the running rate's step per update."""

    def __init__(self, sizes: dict[str, int], floor: float, rate: float, success: dict | None = None):
        self.object_ids, self.floor, self.rate = list(sizes), float(floor), float(rate)
        self.success = success or {o: [None] * int(n) for o, n in sizes.items()}
        if [len(self.success.get(o, [])) for o in self.object_ids] != [int(sizes[o]) for o in self.object_ids]:
            raise ValueError(f"a saved curriculum over {({o: len(s) for o, s in self.success.items()})} references "
                             f"does not fit this run's sets {sizes}; the reference set changed since it was saved")

    def observe(self, batch) -> None:
        """Fold in the episodes that finished in ``batch`` (a rollout batch [envs, time] whose steps carry
        their episode's ``object_index`` and ``reference_index``): per (object, reference) the mean success
        of this update's episodes moves the running rate by ``rate`` (the first one sets it)."""
        done = batch["next", "done"].squeeze(-1)
        objects, references = batch["object_index"][done], batch["reference_index"][done]
        success = batch["next", "success_once"].squeeze(-1)[done].float()
        for o, object_id in enumerate(self.object_ids):
            for k in range(len(self.success[object_id])):
                mine = (objects == o) & (references == k)
                if mine.any():
                    mean, old = success[mine].mean().item(), self.success[object_id][k]
                    self.success[object_id][k] = mean if old is None else old + self.rate * (mean - old)

    def weights(self) -> dict[str, list[float]]:
        """Per object, one drawing weight per reference (the task's ``reference_weights``)."""
        return {o: [1.0 if s is None else self.floor + (1.0 - self.floor) * (1.0 - s) for s in rates]
                for o, rates in self.success.items()}

    def state(self) -> dict:
        """JSON-able: a resumed run continues from it."""
        return dict(success=self.success)

    @classmethod
    def from_state(cls, sizes: dict[str, int], floor: float, rate: float, state: dict | None) -> "ReferenceCurriculum":
        return cls(sizes, floor, rate, None if state is None else {o: list(s) for o, s in state["success"].items()})


def reference_counts(object_ids: list[str], references) -> dict[str, int]:
    """How many references each object's set holds."""
    from unidex_bench.references.sets import resolve_reference_set

    reference_set = resolve_reference_set(references)
    return {o: len(reference_set.pool(o)) for o in object_ids}
