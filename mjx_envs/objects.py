"""BDDL category -> LIBERO object XML (relative to the assets package's ``assets/`` folder).

Facts read from LIBERO's object registry (``libero/envs/objects/*.py``): the class registered for a
category loads ``<family>/<obj>/<obj>.xml`` (``articulated_objects/<obj>.xml`` for articulated
ones). Movable objects get one free joint (damping 0.0005) named ``joint0``; fixtures are loaded
with no joint of their own (their internal drawer/door/knob joints stay).
"""

from __future__ import annotations

__all__ = ["OBJECT_XML", "NO_FREE_JOINT", "FREE_JOINT_DAMPING", "LIBERO_ROBOT_NQ", "libero_free_qpos_index",
           "object_xml"]

_GOOGLE = (
    "akita_black_bowl", "basket", "bigger_akita_black_bowl", "black_bowl", "chefmate_8_frypan",
    "glazed_rim_porcelain_ramekin", "plate", "red_akita_black_bowl", "red_basket", "red_ramekin",
    "white_bowl", "yellow_bowl", "yellow_plate",
)
_HOPE = (
    "alphabet_soup", "bbq_sauce", "bigger_alphabet_soup", "bigger_milk", "blue_ketchup", "butter",
    "chocolate_pudding", "cookies", "cream_cheese", "green_bbq_sauce", "green_butter",
    "green_chocolate_pudding", "green_ketchup", "ketchup", "macaroni_and_cheese", "milk",
    "new_salad_dressing", "orange_juice", "popcorn", "red_alphabet_soup", "red_cream_cheese",
    "red_orange_juice", "red_salad_dressing", "salad_dressing", "tomato_sauce", "yellow_cookies",
    "yellow_milk", "yellow_tomato_sauce",
)
_TURBOSQUID = (
    "black_book", "bowl_drainer", "brown_rack", "desk_caddy", "dining_set_group", "moka_pot",
    "porcelain_mug", "red_coffee_mug", "red_yellow_book", "white_bottle", "white_porcelain_mug",
    "white_storage_box", "white_yellow_mug", "wine_bottle", "wine_rack", "wine_rack_stand",
    "wooden_shelf", "wooden_tray", "wooden_two_layer_shelf", "yellow_book", "yellow_desk_caddy",
    "yellow_moka_pot",
)
_ARTICULATED = (
    "basin_faucet", "faucet", "flat_stove", "microwave", "short_cabinet", "short_fridge",
    "slide_cabinet", "white_cabinet", "window", "wooden_cabinet", "yellow_cabinet", "yellow_stove",
)

OBJECT_XML: dict[str, str] = {
    **{c: f"stable_scanned_objects/{c}/{c}.xml" for c in _GOOGLE},
    "rack": "stable_scanned_objects/simple_rack/simple_rack.xml",
    **{c: f"stable_hope_objects/{c}/{c}.xml" for c in _HOPE},
    **{c: f"turbosquid_objects/{c}/{c}.xml" for c in _TURBOSQUID},
    **{c: f"articulated_objects/{c}.xml" for c in _ARTICULATED},
}
# Categories whose LIBERO class has no free joint even when used as a movable object.
NO_FREE_JOINT = frozenset({"basin_faucet"})
FREE_JOINT_DAMPING = 0.0005

# LIBERO's init states are flattened MuJoCo states: time, then qpos (the robot's 9: arm 7, fingers 2;
# then 7 per free object, xyz + wxyz, in BDDL order; then the fixtures' joints), then qvel likewise.
LIBERO_ROBOT_NQ = 9


def libero_free_qpos_index(k: int) -> int:
    """Row index where the k-th free object's 7 qpos begin in a LIBERO init-state row."""
    return 1 + LIBERO_ROBOT_NQ + 7 * k


def object_xml(category: str) -> str:
    """Relative XML path for a BDDL category (ValueError if LIBERO has no such category)."""
    key = category.lower()
    if key not in OBJECT_XML:
        raise ValueError(f"unknown object category {category!r}; known: {', '.join(sorted(OBJECT_XML))}")
    return OBJECT_XML[key]
