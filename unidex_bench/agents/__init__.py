"""Robot, sensors and controllers. Importing this registers the ``panda_allegro`` agent with ManiSkill."""

from unidex_bench.agents.panda_allegro import PandaAllegro  # noqa: F401
