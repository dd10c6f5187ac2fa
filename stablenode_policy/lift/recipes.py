"""Named training recipes for Lift: the one place each recipe's settings are written.

``stablenode train`` trains :data:`DEFAULT_RECIPE` when no recipe is named; ``--recipe NAME``
picks another, and a flag given beside it overrides that one setting (``--recipe six-demo
--steps 3000``). ``stablenode train --recipe NAME --show-recipe`` prints a recipe as flags. The
Makefile, the benchmarks, the README and the tests read recipes from here.

A recipe's settings are keyed by the ``stablenode train`` option they set (argparse ``dest``
names: ``context_dims`` is ``--context-dims``); a setting a recipe does not name takes the
option's own default (:data:`BASE`). Each recipe names the checkpoint it trained:

- ``image``, the headline: the cube read from pixels alone, the gripper's close learned, four
  latent context coordinates, 1200 synthetic demos over +-3 cm, 3000 steps with a cosine decay
  (``checkpoints/lift120_image.pt``, 1000/1000 on the paper's rectangle);
- ``wide``: the image recipe with the synthetic cubes drawn over the demos' own rectangle
  (``checkpoints/wide120_image.pt``, from demos on the wide rectangle);
- ``six-demo``: six demos and 1200 synthetic ones rendered by the simulator, the cube moved over
  +-3 cm and the arm's start pose drawn again as robosuite's reset draws it, 6000 steps
  (``checkpoints/lift6_image.pt``): with the arm of only six demos in their frames, two of four
  training seeds planned poorly on new scenes;
- ``reactive``: the image recipe trained to re-plan from a live frame every 5 steps, 4000 steps
  (``checkpoints/lift120_reactive.pt``; add ``--replan-data`` pushed demos, ``collect --push``);
- ``paper``: the paper's model as published, one latent coordinate per output, the gripper's
  close read from the cube's true position (privileged), 1000 steps
  (``checkpoints/lift120.pt``).

Recipes of robomimic's next tasks (``stablenode train --task can``), whose model has one
attractor at the demos' end point
(:func:`~stablenode_policy.datasets.training_data.task_training_data`):

- ``can``: the image recipe's model, the whole pick-and-place learned with the gripper's close
  and open, 49 samples per demo for its eight phases, 1000 synthetic demos, the can moved and
  rendered again, and 6000 steps, twice the image recipe's: at 3000 the plans were still
  several millimetres off at the bin's far edge (``checkpoints/can200_image.pt``);
- ``square``: Can's recipe; the model also learns the hand's heading (an eighth output), which
  the tracker turns the hand by, the synthetic nuts are turned as well as moved, and it trains
  for 12000 steps: at 3000 its plans missed the handle by a median 33 mm on the training
  frames themselves, at 12000 by 5 mm (``checkpoints/square200_image.pt``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

__all__ = ["BASE", "DEFAULT_RECIPE", "LIFT_RECIPES", "TASK_RECIPES", "LiftRecipe", "recipe_flag"]


@dataclasses.dataclass(frozen=True)
class LiftRecipe:
    """One named recipe.

    Attributes:
        name: What ``--recipe`` calls it.
        summary: One line for ``--help``.
        settings: ``stablenode train`` option dests and their values.
        checkpoint: The shipped checkpoint this recipe trained, or ``""``.
        task: The task it trains for: ``"lift"``, ``"can"`` or ``"square"``.

    Example:
        :data:`LIFT_RECIPES` holds them by name:

        >>> from stablenode_policy import LIFT_RECIPES
        >>> list(LIFT_RECIPES)
        ['image', 'wide', 'six-demo', 'reactive', 'paper', 'can', 'square']
        >>> paper = LIFT_RECIPES["paper"]
        >>> paper.checkpoint, paper.resolved()["augment"]  # augment: BASE's, as paper sets none
        ('lift120.pt', 0)
        >>> paper.flags()  # stablenode train --recipe paper, spelled out
        ['--gripper', 'privileged', '--context-dims', '0', '--steps', '1000']
    """

    name: str
    summary: str
    settings: Mapping[str, Any]
    checkpoint: str = ""
    task: str = "lift"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.settings) - set(BASE))
        if unknown:
            raise ValueError(f"recipe {self.name!r} sets unknown options {unknown}")
        object.__setattr__(self, "settings", MappingProxyType(dict(self.settings)))

    def resolved(self) -> dict[str, Any]:
        """Every recipe-covered option's value under this recipe (:data:`BASE` filled in)."""
        return {**BASE, **self.settings}

    def flags(self) -> list[str]:
        """The recipe as ``stablenode train`` flags (its own settings only)."""
        return [token for key, value in self.settings.items() for token in recipe_flag(key, value)]


def recipe_flag(key: str, value: Any) -> list[str]:
    """One setting as command-line tokens: ``("augment_rect", (0.03, 0.03))`` ->
    ``["--augment-rect", "0.03", "0.03"]``; a switch is its flag when on, nothing when off."""
    flag = "--" + {"encoder_head": "encoder", "nominal_hidden": "hidden"}.get(key, key).replace(
        "_", "-"
    )
    if isinstance(value, bool):
        return [flag] if value else []
    if isinstance(value, (tuple, list)):
        return [flag, *map(str, value)]
    return [flag, str(value)]


#: The options a recipe may set and their values when it does not: the defaults
#: ``stablenode train`` had before recipes (the paper's model and LIFT_TRAIN); ``demos=None``
#: is every demo of the file (or of ``--filter-key``'s split).
BASE: dict[str, Any] = {
    "demos": None,
    "gripper": "privileged",
    "context_dims": 0,
    "steps": 1000,
    "lr_end": None,
    "augment": 0,
    "augment_rect": None,
    "augment_map": "fitted",
    "augment_arm": False,
    "replan_every": 0,
    "samples": 25,
}

_IMAGE = {
    "gripper": "learned",
    "context_dims": 4,
    "augment": 1200,
    "augment_rect": (0.03, 0.03),
    "steps": 3000,
    "lr_end": 3e-4,
}

# The tasks' (Can, Square): the image recipe's model and its schedule twice as long, 49
# samples per demo for their phases, and 1000 synthetic demos with the object moved
# (datasets.augment_tasks).
_TASK = {k: v for k, v in _IMAGE.items() if not k.startswith("augment")} | {
    "samples": 49,
    "augment": 1000,
    "steps": 6000,
}

#: Every named recipe, the default first.
LIFT_RECIPES: dict[str, LiftRecipe] = {
    r.name: r
    for r in (
        LiftRecipe("image", "the headline: from pixels alone", _IMAGE, "lift120_image.pt"),
        LiftRecipe(
            "wide",
            "image, the synthetic cubes over the demos' own rectangle",
            {k: v for k, v in _IMAGE.items() if k != "augment_rect"},
            "wide120_image.pt",
        ),
        LiftRecipe(
            "six-demo",
            "six demos and 1200 synthetic ones rendered, the arm drawn again",
            {"demos": 6, **_IMAGE, "steps": 6000, "augment_map": "render", "augment_arm": True},
            "lift6_image.pt",
        ),
        LiftRecipe(
            "reactive",
            "image, re-planning from a live frame every 5 steps (add --replan-data)",
            {**_IMAGE, "steps": 4000, "replan_every": 5},
            "lift120_reactive.pt",
        ),
        LiftRecipe(
            "paper",
            "the paper's model: privileged gripper, no context coordinates",
            {"gripper": "privileged", "context_dims": 0, "steps": 1000},
            "lift120.pt",
        ),
        LiftRecipe(
            "can",
            "Can from pixels alone: one attractor over the bin, close and open learned",
            _TASK,
            "can200_image.pt",
            task="can",
        ),
        LiftRecipe(
            "square",
            "Square from pixels alone: Can's recipe, the hand's heading learned too",
            _TASK | {"steps": 12000},
            "square200_image.pt",
            task="square",
        ),
    )
}

#: What ``stablenode train`` trains when no ``--recipe`` is given.
DEFAULT_RECIPE = "image"
#: What ``stablenode train --task T`` trains when no ``--recipe`` is given.
TASK_RECIPES = {"lift": DEFAULT_RECIPE, "can": "can", "square": "square"}
