"""Per-problem-class facts of LIBERO's arenas (numbers read from LIBERO's problem/arena classes).

One :class:`ArenaSpec` per BDDL problem class: which scene XML of the assets package, floor and
wall textures, where the workspace body is, which robot (MountedPanda or OnTheGroundPanda) and
where its base goes, where region sites sit, and the camera poses that LIBERO overwrites.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ArenaSpec", "ARENAS", "arena_for", "FLOOR_STYLE", "WALL_STYLE"]

# robosuite/LIBERO texture styles -> file name in assets/textures
FLOOR_STYLE = {
    "dark": "dark_floor_texture.png",
    "rustic": "rustic_floor.png",
    "light-gray": "light-gray-floor-tile.png",
    "white-marble": "white_marble_floor.png",
    "wood-plank": "seamless_wood_planks_floor.png",
    "brown-ceramic": "brown_ceramic_tile.png",
    "gray-ceramic": "gray_ceramic_tile.png",
    "tile_grigia_caldera": "tile_grigia_caldera_porcelain_floor.png",
}
WALL_STYLE = {
    "light-blue": "light_blue_wall.png",
    "dark-blue": "dark_blue_wall.png",
    "dark-gray-plaster": "dark_gray_plaster.png",
    "gray-plaster": "gray_plaster.png",
    "dark-green": "dark_green_plaster_wall.png",
    "light-gray-plaster": "light-gray-plaster.png",
    "ceramic": "ceramic.png",
    "white": "white_wall.png",
    "yellow-linen": "yellow_linen_wall_texture.png",
}

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # wxyz

_AGENT_TABLE_QUAT = (0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349)
_AGENT_LOW_QUAT = (0.6182166934013367, 0.3432307541370392, 0.3432314395904541, 0.6182177066802979)
_GALLERY = ((2.844547668904445, 2.1279684793440667, 3.128616846013882),
            (0.42261379957199097, 0.23374411463737488, 0.41646939516067505, 0.7702690958976746))
_FRONT_QUAT = (0.56, 0.43, 0.43, 0.56)


@dataclass(frozen=True)
class ArenaSpec:
    """Facts of one LIBERO problem class.

    workspace: fixture name of the support surface in the BDDL (skipped when loading fixtures;
        region names containing it become table-zone sites).
    workspace_body: arena body that region sites are attached to.
    workspace_offset: LIBERO's ``workspace_offset`` (reference point of region ranges, xyz).
    table_full_size / table_friction: only for arenas whose table box LIBERO resizes
        (``configure_location``); None otherwise.
    fixture_z_offset: LIBERO's ``z_offset`` for fixture placement.
    zone_offset: added to a table zone's (cx, cy, 0.02) site position (LIBERO adds the workspace
        offset for non-plain-table problems, kitchen subtracts 0.9 in z).
    robot_base: world position of ``robot0_base``'s bottom reference (``base_xpos_offset``).
    mounted: MountedPanda (RethinkMount) vs OnTheGroundPanda (null mount).
    cameras: name -> (pos, quat wxyz), applied like ``Arena.set_camera`` (edit or append).
    """

    problem_name: str
    scene_xml: str
    floor_style: str
    wall_style: str
    workspace: str
    workspace_body: str
    workspace_offset: Vec3
    fixture_z_offset: float
    zone_offset: Vec3
    robot_base: Vec3
    mounted: bool
    cameras: tuple[tuple[str, Vec3, Quat], ...]
    table_full_size: Vec3 | None = None
    table_friction: Vec3 | None = None

    @property
    def robot_class(self) -> str:
        return "MountedPanda" if self.mounted else "OnTheGroundPanda"


def _cams(agent_pos, agent_quat, front_pos, paper=None):
    cams = [("agentview", agent_pos, agent_quat), ("frontview", front_pos, _FRONT_QUAT),
            ("galleryview",) + _GALLERY]
    if paper is not None:
        cams.append(("paperview",) + paper)
    return tuple(cams)


ARENAS: dict[str, ArenaSpec] = {
    "libero_tabletop_manipulation": ArenaSpec(
        problem_name="libero_tabletop_manipulation",
        scene_xml="scenes/libero_tabletop_base_style.xml",
        floor_style="light-gray", wall_style="light-gray-plaster",
        workspace="main_table", workspace_body="table",
        workspace_offset=(0.0, 0.0, 0.90),
        fixture_z_offset=0.01 - 0.05,
        zone_offset=(0.0, 0.0, 0.0),
        robot_base=(-0.16 - 1.0 / 2, 0.0, 0.0),
        mounted=True,
        cameras=_cams((0.6586131746834771, 0.0, 1.6103500240372423), _AGENT_TABLE_QUAT, (1.0, 0.0, 1.48)),
        table_full_size=(1.0, 1.2, 0.05), table_friction=(0.6, 0.005, 0.0001),
    ),
    "libero_kitchen_tabletop_manipulation": ArenaSpec(
        problem_name="libero_kitchen_tabletop_manipulation",
        scene_xml="scenes/libero_kitchen_tabletop_base_style.xml",
        floor_style="gray-ceramic", wall_style="yellow-linen",
        workspace="kitchen_table", workspace_body="table",
        workspace_offset=(0.0, 0.0, 0.90),
        fixture_z_offset=0.01 - 0.05,
        zone_offset=(0.0, 0.0, 0.90 - 0.90 - 0.02),  # z_offset 0.9 then -0.9
        robot_base=(-0.16 - 1.0 / 2, 0.0, 0.0),
        mounted=True,
        cameras=_cams((0.6586131746834771, 0.0, 1.6103500240372423), _AGENT_TABLE_QUAT, (1.0, 0.0, 1.48),
                      ((2.1, 0.535, 2.075), (0.513, 0.353, 0.443, 0.645))),
        table_full_size=(1.0, 1.2, 0.05), table_friction=(1.0, 0.005, 0.0001),
    ),
    "libero_floor_manipulation": ArenaSpec(
        problem_name="libero_floor_manipulation",
        scene_xml="scenes/libero_floor_base_style.xml",
        floor_style="light-gray", wall_style="light-gray-plaster",
        workspace="floor", workspace_body="floor",
        workspace_offset=(0.0, 0.0, -0.035),
        fixture_z_offset=-0.025,
        zone_offset=(0.0, 0.0, 0.0),
        robot_base=(-0.6, 0.0, 0.0),
        mounted=False,
        cameras=_cams((0.8965773716836134, 5.216182733499864e-07, 0.65), _AGENT_LOW_QUAT, (1.0, 0.0, 0.65)),
    ),
    "libero_living_room_tabletop_manipulation": ArenaSpec(
        problem_name="libero_living_room_tabletop_manipulation",
        scene_xml="scenes/libero_living_room_tabletop_base_style.xml",
        floor_style="wood-plank", wall_style="light-gray-plaster",
        workspace="living_room_table", workspace_body="living_room_table",
        workspace_offset=(0.0, 0.0, 0.41),
        fixture_z_offset=0.01 - 0.024,
        zone_offset=(0.0, 0.0, 0.41 - 0.02),  # TargetZone z_offset = workspace z (replaces 0.02)
        robot_base=(-0.16 - 0.70 / 2, 0.0, 0.42),
        mounted=False,
        cameras=_cams((0.6065773716836134, 0.0, 0.96), _AGENT_LOW_QUAT, (1.5, 0.0, 0.9),
                      ((2.1, 0.735, 1.875), (0.513, 0.353, 0.443, 0.645))),
    ),
    "libero_study_tabletop_manipulation": ArenaSpec(
        problem_name="libero_study_tabletop_manipulation",
        scene_xml="scenes/libero_study_base_style.xml",
        floor_style="light-gray", wall_style="light-gray-plaster",
        workspace="study_table", workspace_body="study_table",
        workspace_offset=(-0.2, 0.0, 0.867),
        fixture_z_offset=0.01 - 0.05,
        zone_offset=(-0.2, 0.0, 0.867 - 0.02),
        robot_base=(-0.25 - 1.0 / 2, 0.0, 0.0),
        mounted=True,
        cameras=_cams((0.4586131746834771, 0.0, 1.6103500240372423), _AGENT_TABLE_QUAT, (1.0, 0.0, 1.48),
                      ((2.1, 0.535, 2.075), (0.513, 0.353, 0.443, 0.645))),
    ),
}


def arena_for(problem_name: str) -> ArenaSpec:
    key = problem_name.lower()
    if key not in ARENAS:
        raise ValueError(f"unsupported BDDL problem class {problem_name!r}; supported: {', '.join(ARENAS)}")
    return ARENAS[key]
