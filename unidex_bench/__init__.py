"""unidex-bench: ManiSkill3 visuo-tactile dexterous grasp-and-lift benchmark (UniDex-ViTac).

``import unidex_bench`` registers the ``panda_allegro`` agent and the tasks with ManiSkill and gymnasium.
"""

from unidex_bench import agents, tasks  # noqa: F401

__version__ = "0.1.0"
