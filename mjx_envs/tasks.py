"""The four LIBERO suites, 10 tasks each, in LIBERO's order (``task_order_index=0``).

``task.language`` is derived from the file name exactly as LIBERO's ``grab_language_from_filename``
does (this is what evaluators feed to policies); the BDDL ``(:language ...)`` is
``task.problem().language``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

__all__ = ["Task", "SUITES", "MAX_STEPS", "suite_names", "get_task", "get_suite", "language_from_name"]

_TASK_NAMES: dict[str, tuple[str, ...]] = {
    "libero_spatial": (
        "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate",
    ),
    "libero_object": (
        "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
        "pick_up_the_cream_cheese_and_place_it_in_the_basket",
        "pick_up_the_salad_dressing_and_place_it_in_the_basket",
        "pick_up_the_bbq_sauce_and_place_it_in_the_basket",
        "pick_up_the_ketchup_and_place_it_in_the_basket",
        "pick_up_the_tomato_sauce_and_place_it_in_the_basket",
        "pick_up_the_butter_and_place_it_in_the_basket",
        "pick_up_the_milk_and_place_it_in_the_basket",
        "pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
        "pick_up_the_orange_juice_and_place_it_in_the_basket",
    ),
    "libero_goal": (
        "open_the_middle_drawer_of_the_cabinet",
        "put_the_bowl_on_the_stove",
        "put_the_wine_bottle_on_top_of_the_cabinet",
        "open_the_top_drawer_and_put_the_bowl_inside",
        "put_the_bowl_on_top_of_the_cabinet",
        "push_the_plate_to_the_front_of_the_stove",
        "put_the_cream_cheese_in_the_bowl",
        "turn_on_the_stove",
        "put_the_bowl_on_the_plate",
        "put_the_wine_bottle_on_the_rack",
    ),
    "libero_10": (
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
        "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
        "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
        "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
        "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
    ),
}

# Evaluation horizon in policy steps (openpi's LIBERO example; LIBERO.md §3).
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}
SUITES = tuple(_TASK_NAMES)


def language_from_name(name: str) -> str:
    """LIBERO's ``grab_language_from_filename``: drop a ``<SCENE>n_`` prefix, '_' -> ' '."""
    if name.endswith(".bddl"):
        name = name[: -len(".bddl")]
    if name[:1].isupper():
        i = name.find("SCENE")
        # 'SCENE' + one digit + '_' (7 chars) or 'SCENE10_' (8 chars)
        skip = 8 if "SCENE10" in name else 7
        name = name[i + skip:]
    return " ".join(name.split("_"))


@dataclass(frozen=True)
class Task:
    suite: str
    task_id: int
    name: str  # file stem; libero_10 keeps the scene prefix
    language: str  # policy instruction (from the file name)
    max_steps: int

    @property
    def bddl_file(self) -> str:
        return f"{self.name}.bddl"

    @property
    def init_states_file(self) -> str:
        return f"{self.name}.pruned_init.npz"

    def bddl_path(self):
        from mjx_envs.sources import bddl_path

        return bddl_path(self.suite, self.name)

    def problem(self):
        """The parsed BDDL (:class:`mjx_envs.bddl.Problem`)."""
        return _problem(self.suite, self.name)

    def init_states(self):
        """float64 ``[50, 1 + nq + nv]``."""
        from mjx_envs.sources import init_states

        return init_states(self.suite, self.name)


# BDDL files that a scene bundle carries (scene.task_scene registers them), for machines without the
# LIBERO sources: (suite, task name) -> path. Consulted before the sources.
_BUNDLED_BDDL: dict[tuple[str, str], str] = {}


def register_bundled_bddl(suite: str, name: str, path) -> None:
    key = (suite, name)
    if _BUNDLED_BDDL.get(key) != str(path):
        _BUNDLED_BDDL[key] = str(path)
        _problem.cache_clear()


@functools.lru_cache(maxsize=None)
def _problem(suite: str, name: str):
    from mjx_envs.bddl import load_bddl

    path = _BUNDLED_BDDL.get((suite, name))
    if path is None:
        from mjx_envs.sources import bddl_path

        path = bddl_path(suite, name)
    return load_bddl(path)


def suite_names() -> tuple[str, ...]:
    return SUITES


def _check_suite(suite: str) -> None:
    if suite not in _TASK_NAMES:
        raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")


def get_task(suite: str, task_id: int) -> Task:
    """Task ``task_id`` (0..9) of ``suite``; ValueError lists the valid choices."""
    _check_suite(suite)
    names = _TASK_NAMES[suite]
    if not isinstance(task_id, int) or not 0 <= task_id < len(names):
        raise ValueError(f"unknown task id {task_id!r} for {suite}; valid ids: 0..{len(names) - 1}")
    name = names[task_id]
    return Task(suite, task_id, name, language_from_name(name), MAX_STEPS[suite])


def get_suite(suite: str) -> tuple[Task, ...]:
    _check_suite(suite)
    return tuple(get_task(suite, i) for i in range(len(_TASK_NAMES[suite])))
