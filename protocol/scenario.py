"""The scenario schema: everything one run needs, as frozen dataclasses, each rule written once.

A scenario crosses a file boundary (TOML files, shipped or the user's), so it lives in `protocol`:
both `agent` (the algorithm parameters) and `world` (vehicles, obstacles, wind) read it and neither
may import the other. Every length is metres, every time seconds, the frame is ENU (x east, y north,
z up). Defaults are the project's documented choices (docs/algorithm.md).

This module is the one source of each field's type, bounds and default. A field's bounds are
`msgspec.Meta` constraints on its annotation (`Positive`, `Probability`, ...); every float is
finite (bounded by +-`FLOAT_MAX`, which NaN and infinities fail) and every int fits in int64
(`INT64_MAX`; an agent count in `MAX_AGENTS`). `protocol.scenario_check`
converts data to these types with `msgspec.convert` and adds the few rules that tie several fields
together; `OBSTACLE_KIND_FIELDS` holds the bounds of an obstacle's fields that only its kind uses.
Signs of the Boids weights are left free on purpose: Table 1 makes two of them negative,
experiments may flip them. The tables stay frozen dataclasses (msgspec converts to them with the
same bounds as to its own Structs), so `dataclasses.replace` keeps working wherever code varies a
scenario. The module is over 400 lines because the whole schema reads in one place.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from msgspec import Meta

from protocol.limits import (
    FLOAT_MAX,
    INT64_MAX,
    MAX_AGENTS,
    MAX_FENCE_VERTICES,
    MAX_FENCE_VOLUMES,
    MAX_LAPS,
)

__all__ = [
    "AgentsConfig",
    "ALGORITHM_PRESETS",
    "AlgorithmConfig",
    "AlgorithmPreset",
    "AutopilotKind",
    "MavlinkConfig",
    "AvoidanceLaw",
    "CommsConfig",
    "Controller",
    "FenceConfig",
    "FenceVolume",
    "FenceVolumeKind",
    "FormationConfig",
    "GroundConfig",
    "GroundKind",
    "FormationLaw",
    "InitialFormation",
    "LineAxis",
    "MetricsConfig",
    "OBSTACLE_KIND_FIELDS",
    "ObstacleConfig",
    "ObstacleKind",
    "ObstacleMapConfig",
    "ObstacleRepulsion",
    "Orientation",
    "RouteConfig",
    "RouteKind",
    "RunConfig",
    "Scenario",
    "SensorConfig",
    "Shape",
    "SlotAssignment",
    "SlotObjective",
    "StructureFeedback",
    "VehicleConfig",
    "WindAxis",
    "WindConfig",
]

# --- field types with their bounds ------------------------------------------------------------

Number = Annotated[float, Meta(ge=-FLOAT_MAX, le=FLOAT_MAX)]
Positive = Annotated[float, Meta(gt=0, le=FLOAT_MAX)]
NonNegative = Annotated[float, Meta(ge=0, le=FLOAT_MAX)]
Probability = Annotated[float, Meta(ge=0, le=1)]
UnitOpenBelow = Annotated[float, Meta(gt=0, le=1)]  # (0, 1]
UnitOpenAbove = Annotated[float, Meta(ge=0, lt=1)]  # [0, 1)
AtLeastOne = Annotated[int, Meta(ge=1, le=INT64_MAX)]
NonNegativeInt = Annotated[int, Meta(ge=0, le=INT64_MAX)]
AgentCount = Annotated[int, Meta(ge=1, le=MAX_AGENTS)]
Latitude = Annotated[float, Meta(ge=-89, le=89, description="a latitude in [-89, 89]")]
Longitude = Annotated[float, Meta(ge=-180, le=180, description="a longitude in [-180, 180]")]
Altitude = Annotated[float, Meta(ge=-500, le=10000, description="an altitude in [-500, 10000]")]

Vec2 = tuple[Number, Number]
Vec3 = tuple[Number, Number, Number]
NonNegativeVec3 = tuple[NonNegative, NonNegative, NonNegative]
PositiveVec3 = tuple[Positive, Positive, Positive]


class Shape(enum.StrEnum):
    """Formation shapes of the paper (Eqs 4-13)."""

    LINE = "line"
    CIRCLE = "circle"
    TRIANGLE = "triangle"


class Orientation(enum.StrEnum):
    """How the virtual structure is turned: fixed heading, or along the direction of travel."""

    FIXED = "fixed"
    TRAVEL = "travel"


class LineAxis(enum.StrEnum):
    """The axis Eq 4 leaves open: abreast (across the heading) or in file (along the heading)."""

    LATERAL = "lateral"
    LONGITUDINAL = "longitudinal"


class FormationLaw(enum.StrEnum):
    """Reading of Eqs 15-17 (docs/algorithm.md, note 5).

    `paper`: V_new = V_i + (1 - W_vector) W_from D_i + W_destination D_dest (as printed; undamped).
    `structure`: the V_i of Eq 15 is the virtual structure's velocity, the V_i term of Eq 17 is the
    agent's own: V_new = (1 - W_vector)(V_c + W_from D_i) + W_vector V_i (damped; the default).
    """

    PAPER = "paper"
    STRUCTURE = "structure"


class AvoidanceLaw(enum.StrEnum):
    """Reading of Eqs 22-23 (docs/algorithm.md, note 9).

    `momentum`: F_avoid = f_oc + V_i as printed, so V_new = V_i + W_adjust * (forces).
    `damped`: V_i counted once, V_new = (1 - W_adjust) V_i + W_adjust * (forces).
    """

    MOMENTUM = "momentum"
    DAMPED = "damped"


class ObstacleRepulsion(enum.StrEnum):
    """Eq 19: repel from the mean of the obstacle points (`mean`) or sum per point (`sum`)."""

    MEAN = "mean"
    SUM = "sum"


class StructureFeedback(enum.StrEnum):
    """Reading of Eq 18 (docs/algorithm.md, note 7).

    `mean`: V_c = V_dest - W_restore * mean_j(D_j): the structure waits for agents that lag.
    `sum`: V_c = V_dest + W_restore * sum_j(D_j), as printed (no 1/N, the printed sign).
    """

    MEAN = "mean"
    SUM = "sum"


class Controller(enum.StrEnum):
    """Which controller flies the agents (docs/algorithm.md).

    `boids`: the paper's leaderless algorithm; `leader-follower`: the baseline the paper compares
    with (Fig 8): the lowest-id member flies the route, every other agent tracks its slot's
    offset from the leader's broadcast state (agent.leader), with the same avoidance and limits.
    """

    BOIDS = "boids"
    LEADER_FOLLOWER = "leader-follower"


class AlgorithmPreset(enum.StrEnum):
    """Named sets of `[algorithm]` fields (`ALGORITHM_PRESETS`; docs/algorithm.md).

    `defaults`: the schema's defaults; `printed`: the paper's algorithm as printed, with only
    the readings without which an equation cannot be evaluated, and none of the additions;
    `no-liveness`: the defaults without the liveness rules (docs/algorithm.md "Liveness").
    `leader-follower`: the defaults with the leader-follower baseline as the controller.
    """

    DEFAULTS = "defaults"
    PRINTED = "printed"
    NO_LIVENESS = "no-liveness"
    LEADER_FOLLOWER = "leader-follower"


class SlotAssignment(enum.StrEnum):
    """Which agent flies to which slot (agent.assignment, docs/algorithm.md "Slot assignment").

    `id`: slot i is the agent's rank among the member ids (the paper's reading of Eqs 4-13);
    `swap`: from that ranking, pairwise exchanges that lower `slot_objective`, decided by each
    agent from its own tables.
    """

    ID = "id"
    SWAP = "swap"


class SlotObjective(enum.StrEnum):
    """What the exchanges of `slot_assignment = "swap"` lower: the sum of squared distances to
    the slots, or the largest distance first (the sum of squares breaking ties)."""

    SUM_SQUARES = "sum-squares"
    BOTTLENECK = "bottleneck"


class InitialFormation(enum.StrEnum):
    """Section 3.2: how the structure moves before the formation is first complete.

    `virtual-target`: toward a virtual target point circling the swarm (the paper's strategy);
    `hold`: the structure waits at its initial centre; `none`: straight to the destination.
    """

    VIRTUAL_TARGET = "virtual-target"
    HOLD = "hold"
    NONE = "none"


class RouteKind(enum.StrEnum):
    POINT = "point"
    WAYPOINTS = "waypoints"
    FIGURE_EIGHT = "figure-eight"


class ObstacleKind(enum.StrEnum):
    BOX = "box"
    SPHERE = "sphere"
    CYLINDER = "cylinder"
    UNION = "union"


class WindAxis(enum.StrEnum):
    X = "x"
    Y = "y"
    Z = "z"


@dataclass(frozen=True)
class AgentsConfig:
    """The swarm at start: `count` agents, uniformly random in a box, random speeds.

    Positions are drawn so that no two agents start closer than `min_start_separation_m`.
    `count` is at most `protocol.limits.MAX_AGENTS`.
    """

    count: AgentCount = 10
    start_centre_m: Vec3 = (0.0, 0.0, 20.0)
    start_extent_m: NonNegativeVec3 = (40.0, 40.0, 10.0)
    start_speed_max_m_s: Number = 2.0
    min_start_separation_m: Number = 5.0


@dataclass(frozen=True)
class FormationConfig:
    """Shape and spacing D of the virtual structure (Eqs 4-13), horizontal by default."""

    shape: Shape = Shape.LINE
    spacing_m: Positive = 6.0
    orientation: Orientation = Orientation.FIXED
    heading_deg: Number = 0.0
    line_axis: LineAxis = LineAxis.LATERAL
    max_turn_rate_deg_s: Positive = 30.0


@dataclass(frozen=True)
class RouteConfig:
    """Where the structure goes. `point`: to `destination_m`; `waypoints`: through `waypoints_m`
    in order; `figure-eight`: two circles of `radius_m` around `centre_m`, `laps` times."""

    kind: RouteKind = RouteKind.POINT
    destination_m: Vec3 = (150.0, 0.0, 20.0)
    waypoints_m: tuple[Vec3, ...] = ()
    centre_m: Vec3 = (0.0, 0.0, 20.0)
    radius_m: Positive = 65.0
    laps: Annotated[int, Meta(ge=1, le=MAX_LAPS)] = 1
    arrive_radius_m: Positive = 2.0
    waypoint_radius_m: Positive = 8.0

    @property
    def end_m(self) -> Vec3:
        """Where the route ends: the destination, the last waypoint, or (a closed figure-eight)
        its centre."""
        if self.kind == RouteKind.WAYPOINTS and self.waypoints_m:
            return self.waypoints_m[-1]
        if self.kind == RouteKind.FIGURE_EIGHT:
            return self.centre_m
        return self.destination_m


@dataclass(frozen=True)
class ObstacleConfig:
    """One obstacle. `box`: `centre_m`, `size_m` (full extents), `yaw_deg`; `sphere`: `centre_m`,
    `radius_m`; `cylinder` (vertical): `centre_m` (centre of the base), `radius_m`, `height_m`;
    `union`: `parts` (boxes, spheres, cylinders), treated as one obstacle."""

    kind: ObstacleKind
    name: str = ""
    centre_m: Vec3 = (0.0, 0.0, 0.0)
    size_m: Vec3 = (1.0, 1.0, 1.0)
    yaw_deg: Number = 0.0
    radius_m: Number = 1.0
    height_m: Number = 1.0
    parts: tuple[ObstacleConfig, ...] = ()


_NO_PARTS = Meta(max_length=0, description="no parts (only a union has parts)")
_SOME_PARTS = Meta(min_length=1, description="at least 1 part for kind 'union'")

# The bounds of the obstacle fields a kind uses (a box has no radius: any finite radius_m is
# ignored there). A union's parts are boxes, spheres or cylinders, checked as obstacles.
OBSTACLE_KIND_FIELDS: dict[ObstacleKind, dict[str, Any]] = {
    ObstacleKind.BOX: {
        "size_m": PositiveVec3,
        "parts": Annotated[tuple[ObstacleConfig, ...], _NO_PARTS],
    },
    ObstacleKind.SPHERE: {
        "radius_m": Positive,
        "parts": Annotated[tuple[ObstacleConfig, ...], _NO_PARTS],
    },
    ObstacleKind.CYLINDER: {
        "radius_m": Positive,
        "height_m": Positive,
        "parts": Annotated[tuple[ObstacleConfig, ...], _NO_PARTS],
    },
    ObstacleKind.UNION: {"parts": Annotated[tuple[ObstacleConfig, ...], _SOME_PARTS]},
}


class GroundKind(enum.StrEnum):
    """The ground surface (`protocol.ground`): flat at z = 0, a heightmap file, or terrain."""

    FLAT = "flat"
    HEIGHTMAP = "heightmap"
    TERRAIN = "terrain"


@dataclass(frozen=True)
class GroundConfig:
    """The ground: always there; an agent below it has collided (`protocol.ground`).

    `flat`: z = 0 everywhere. `heightmap`: `file` (a `.npy` 2-D array of heights in metres, row
    j along y, column i along x, or a `.csv` of the same; relative to the scenario file), cell
    (0, 0) at `origin_m` (x, y), `cell_m` apart, bilinear between cells and held at the edge
    beyond. `terrain`: a smooth seeded surface (`seed`) with hills about `feature_m` across,
    between z = 0 and z = `relief_m`.
    """

    kind: GroundKind = GroundKind.FLAT
    file: str = ""
    origin_m: Vec2 = (0.0, 0.0)
    cell_m: Positive = 1.0
    relief_m: NonNegative = 5.0
    feature_m: Positive = 60.0
    seed: NonNegativeInt = 0


class FenceVolumeKind(enum.StrEnum):
    BOX = "box"
    POLYGON = "polygon"


_FENCE_VERTICES = Meta(
    max_length=MAX_FENCE_VERTICES, description=f"at most {MAX_FENCE_VERTICES} [x, y] vertices"
)


@dataclass(frozen=True)
class FenceVolume:
    """A keep-in or keep-out volume. `box`: `centre_m` and full `size_m`, turned by `yaw_deg`
    about z; `polygon`: `vertices_m` (3 or more [x, y], a simple polygon, either winding) between
    `floor_m` and `ceiling_m` (absolute z, metres). Both are vertical prisms (`agent.fence`)."""

    kind: FenceVolumeKind
    name: str = ""
    centre_m: Vec3 = (0.0, 0.0, 0.0)
    size_m: PositiveVec3 = (1.0, 1.0, 1.0)
    yaw_deg: Number = 0.0
    vertices_m: Annotated[tuple[Vec2, ...], _FENCE_VERTICES] = ()
    floor_m: Number = 0.0
    ceiling_m: Number = 100.0


_FENCE_VOLUMES = Meta(
    max_length=MAX_FENCE_VOLUMES, description=f"at most {MAX_FENCE_VOLUMES} volumes"
)
_ONE_KEEP_IN = Meta(max_length=1, description="at most 1 volume")


@dataclass(frozen=True)
class FenceConfig:
    """Altitude limits and geofence, hard constraints on every command (`agent.fence`).

    The ground is always a floor: with `enabled = false` (the default) the agents keep only the
    ground below them (their stopping point at least `margin_m` above it). With `enabled = true`:
    height above ground in [`min_altitude_m`, `max_altitude_m`], inside `keep_in` (at most one
    volume; none: no horizontal limit), outside every `keep_out` volume. `margin_m`: how far
    inside the fence an agent's stopping point stays; `return_speed_m_s`: how fast an agent
    outside the fence flies back in (before anything else).
    """

    enabled: bool = False
    min_altitude_m: NonNegative = 0.0
    max_altitude_m: Positive = 120.0
    keep_in: Annotated[tuple[FenceVolume, ...], _ONE_KEEP_IN] = ()
    keep_out: Annotated[tuple[FenceVolume, ...], _FENCE_VOLUMES] = ()
    margin_m: NonNegative = 1.0
    return_speed_m_s: Positive = 2.0


@dataclass(frozen=True)
class WindConfig:
    """Perlin-noise wind on one axis (section 5.6): `intensity_m_s` scales the gust speed,
    `turbulence` (0..1) the share of the fast octaves, `frequency_hz` how fast it varies."""

    enabled: bool = False
    axis: WindAxis = WindAxis.Y
    intensity_m_s: NonNegative = 1.0
    turbulence: Probability = 0.3
    frequency_hz: Positive = 0.7


@dataclass(frozen=True)
class VehicleConfig:
    """A multicopter tracking velocity setpoints: first-order lag `response_time_s`, limited by
    `max_accel_m_s2` and `max_speed_m_s`; a command older than `command_timeout_s` means hold."""

    max_speed_m_s: Positive = 12.0
    max_accel_m_s2: Positive = 10.0
    response_time_s: Positive = 0.15
    command_timeout_s: Positive = 0.5


@dataclass(frozen=True)
class SensorConfig:
    """Range-limited obstacle sensor: the closest surface point of each obstacle in range."""

    range_m: Positive = 15.0


Charted = Annotated[
    Literal["all", "none"] | tuple[NonNegativeInt, ...],
    Meta(description="'all', 'none' or an array of obstacle indices"),
]


@dataclass(frozen=True)
class ObstacleMapConfig:
    """The obstacle map every agent carries with its mission (`agent.chart`, docs/algorithm.md,
    "Obstacle map"): which of the scenario's `obstacles` are charted, `"all"` (the default: an
    obstacle written in the mission is known to every agent), `"none"` (every obstacle is known
    only through the sensor) or their indices in `obstacles`. Each agent reads the charted ones
    around its own position, as far as `range_m`, with the sensor's geometry; an uncharted
    obstacle is seen only by the sensor. With the default range (the sensor's default) and every
    obstacle charted, a simulated agent reads exactly what its sensor reads."""

    charted: Charted = "all"
    range_m: Positive = 15.0


@dataclass(frozen=True)
class CommsConfig:
    """Broadcast radius R and message staleness, and the impairment of each receive path.

    The impairment (`protocol.impairment`) is decided per message from (seed, sender, receiver,
    sequence number), so a run is reproducible; all zero means none.
    `latency_ms`: fixed delay added to every delivered message, milliseconds, >= 0.
    `jitter_ms`: extra delay, uniform in [0, jitter_ms] per message, milliseconds, >= 0 (never
    negative, so messages can arrive out of order).
    `dropout`: long-run fraction of messages lost, in [0, 1).
    `burst`: mean length of a loss burst, in messages, >= 0. 0 or 1: each message is lost
    independently with probability `dropout`; above 1: Gilbert-Elliott loss per directed link
    (every message lost in the bad state, none in the good one; P(bad -> good) = 1 / burst), which
    requires dropout <= burst / (1 + burst).
    """

    broadcast_radius_m: Positive = 60.0
    stale_after_s: Positive = 1.0
    table_capacity: AgentCount = 64
    latency_ms: NonNegative = 0.0
    jitter_ms: NonNegative = 0.0
    dropout: UnitOpenAbove = 0.0
    burst: NonNegative = 0.0


@dataclass(frozen=True)
class AlgorithmConfig:
    """Every weight and radius of the paper's algorithm (docs/algorithm.md, equation by equation).

    Radii: `neighbour_radius_m` (neighbour boundary), `exclusion_radius_m` (exclusion boundary:
    collision-risk agents, and obstacles), `obstacle_radius_m` (obstacle boundary R of Eq 21).
    Weights of Table 1 (`w_obstacle`, `w_separation`, `w_cohesion`, `w_alignment`) and the ones
    the paper leaves open. Gains that multiply a distance have unit 1/s.
    `preset` names the `ALGORITHM_PRESETS` entry a file's `[algorithm]` table started from: the
    preset sets every field it names, a field the file also gives wins (`protocol.scenario_check`
    resolves it when a file is read; here it only records the name).
    `controller` picks the paper's algorithm or the leader-follower baseline; the baseline's
    gains are `leader_gain` (1/s, the follower's offset-tracking gain) and `leader_feedforward`
    (the weight of the leader's velocity in the follower's command).
    """

    preset: AlgorithmPreset = AlgorithmPreset.DEFAULTS
    controller: Controller = Controller.BOIDS
    leader_gain: NonNegative = 2.0
    leader_feedforward: NonNegative = 1.0
    neighbour_radius_m: Positive = 20.0
    exclusion_radius_m: Positive = 3.0
    obstacle_radius_m: Positive = 6.0
    w_obstacle: Number = -1.2
    w_separation: Number = -1.0
    w_cohesion: Number = 0.15
    w_alignment: Number = 0.01
    w_adjust: UnitOpenBelow = 0.5
    alpha: UnitOpenBelow = 0.25
    w_from: Number = 2.0
    w_vector: UnitOpenAbove = 0.0
    w_destination: Number = 0.5
    w_restore: Number = 0.5
    v_min_m_s: NonNegative = 0.0
    v_max_m_s: Positive = 10.0
    structure_speed_m_s: Positive = 4.0
    formation_law: FormationLaw = FormationLaw.STRUCTURE
    structure_feedback: StructureFeedback = StructureFeedback.MEAN
    obstacle_repulsion: ObstacleRepulsion = ObstacleRepulsion.SUM
    avoidance_law: AvoidanceLaw = AvoidanceLaw.DAMPED
    initial_formation: InitialFormation = InitialFormation.VIRTUAL_TARGET
    virtual_target_radius_m: NonNegative = 5.0
    virtual_target_rate_rad_s: Number = 0.3
    formation_tolerance_m: Positive = 1.0
    consensus_gain: NonNegative = 0.2
    w_escape: Number = 1.0
    brake_accel_m_s2: Number = 4.0
    brake_margin_m: Number = 1.5
    brake_margin_agent_m: Number = 1.5
    # Late peer data (agent.peer_age, docs/algorithm.md "Late peer data"); 0 switches it off.
    peer_accel_m_s2: NonNegative = 10.0
    late_after_s: NonNegative = 0.2
    late_reach_m: Positive = 3.0
    init_wait_s: NonNegative = 0.5
    # Liveness (agent.liveness, docs/algorithm.md "Liveness"); preset `no-liveness` turns it off.
    bounded_wait: bool = True
    bounded_wait_s: Positive = 10.0
    lag_m: Positive = 3.0
    form_wait_s: Positive = 60.0
    stuck_escape: bool = True
    stuck_after_s: Positive = 5.0
    stuck_progress_m: Positive = 1.0
    escape_max_s: Positive = 60.0
    escape_speed_m_s: Positive = 5.0
    escape_standoff_m: Positive = 5.0
    rally_point: bool = True
    chart_route: bool = True  # agent.plan: legs led round the charted obstacles that block them
    # Slot assignment (agent.assignment, docs/algorithm.md "Slot assignment").
    slot_assignment: SlotAssignment = SlotAssignment.SWAP
    slot_objective: SlotObjective = SlotObjective.SUM_SQUARES
    slot_phase_s: Positive = 0.02  # one tick at 50 Hz (agent.assignment.phase_length)


# What each preset sets (docs/algorithm.md, "The paper's algorithm as printed", says why). Both
# name the same fields: the readings of the printed equations and the additions. A field not
# named is a value the paper leaves open, or a reading without which the printed equation cannot
# be evaluated (Eq 21's direction, Eq 13's interpolation): no preset changes it.
_PRINTED: dict[str, Any] = {
    "formation_law": FormationLaw.PAPER,  # Eqs 15-17 as printed: undamped
    "structure_feedback": StructureFeedback.SUM,  # Eq 18 as printed
    "w_restore": -0.5,  # Eq 18's open weight, its sign as the text asks (the others wait)
    "obstacle_repulsion": ObstacleRepulsion.MEAN,  # Eq 19: one mean obstacle point
    "avoidance_law": AvoidanceLaw.MOMENTUM,  # Eqs 22-23: V_i counted twice
    "initial_formation": InitialFormation.VIRTUAL_TARGET,  # section 3.2
    "consensus_gain": 0.0,  # addition off: no consensus of the structure estimates
    "w_escape": 0.0,  # addition off: no tangential escape
    "brake_accel_m_s2": 0.0,  # addition off: no braking-distance limit
    "peer_accel_m_s2": 0.0,  # addition off: old peer data counts as fresh
    "bounded_wait": False,  # addition off: the structure waits as long as Eq 18 says
    "stuck_escape": False,  # addition off: no stuck detection, no boundary following
    "rally_point": False,  # addition off: an agent that hears nobody starts its own structure
    "chart_route": False,  # addition off: the route is flown as given, whatever the map holds
    "slot_assignment": SlotAssignment.ID,  # Eqs 4-13: slot i is the rank of the agent's id
}
ALGORITHM_PRESETS: dict[AlgorithmPreset, dict[str, Any]] = {
    AlgorithmPreset.DEFAULTS: {k: getattr(AlgorithmConfig(), k) for k in (*_PRINTED, "controller")},
    AlgorithmPreset.PRINTED: _PRINTED,
    AlgorithmPreset.NO_LIVENESS: {
        "bounded_wait": False,
        "stuck_escape": False,
        "rally_point": False,
        "chart_route": False,
    },
    AlgorithmPreset.LEADER_FOLLOWER: {"controller": Controller.LEADER_FOLLOWER},
}


@dataclass(frozen=True)
class RunConfig:
    """Rates and length: one frame is one control tick of `1 / control_rate_hz` seconds.

    A run ends at `max_duration_s` (frame `Scenario.frames`), or earlier: on arrival
    (`stop_on_arrival`), when the formation is first complete (`stop_on_formation`), or when it
    has recovered from an encounter with an obstacle, complete again after the last agent left
    that obstacle's boundary (`stop_after_recovery`, `world.rules.Recovery`; the experiments use
    these).
    """

    control_rate_hz: Positive = 50.0
    max_duration_s: Positive = 120.0
    stop_on_arrival: bool = True
    stop_on_formation: bool = False
    stop_after_recovery: bool = False


class AutopilotKind(enum.StrEnum):
    """The autopilot a MAVLink vehicle runs (and the world poses as)."""

    ARDUPILOT = "ardupilot"
    PX4 = "px4"


@dataclass(frozen=True)
class MavlinkConfig:
    """MAVLink vehicles (`skyflock run --vehicles mavlink`, `skyflock world --mavlink`).

    Vehicle i runs `autopilots[i % len(autopilots)]` (the default mixes both flavours). All
    vehicles share the geodetic origin of the world frame (default: PX4 SITL's home in Zurich).
    Each takes off from the ground below its start position to the start centre's altitude;
    the flight (frame 0) starts when every vehicle is airborne under its agent, or after
    `preflight_timeout_s` with those that are.
    """

    autopilots: Annotated[
        tuple[AutopilotKind, ...], Meta(min_length=1, description="a non-empty array")
    ] = (AutopilotKind.ARDUPILOT, AutopilotKind.PX4)
    origin_lat_deg: Latitude = 47.397742
    origin_lon_deg: Longitude = 8.545594
    origin_alt_m: Altitude = 488.0
    preflight_timeout_s: Positive = 60.0


@dataclass(frozen=True)
class MetricsConfig:
    """Agents closer than `collision_distance_m` (centre to centre) count as a collision."""

    collision_distance_m: Positive = 1.0


@dataclass(frozen=True)
class Scenario:
    name: str = "unnamed"
    description: str = ""
    seed: NonNegativeInt = 0
    agents: AgentsConfig = field(default_factory=AgentsConfig)
    formation: FormationConfig = field(default_factory=FormationConfig)
    route: RouteConfig = field(default_factory=RouteConfig)
    obstacles: tuple[ObstacleConfig, ...] = ()
    obstacle_map: ObstacleMapConfig = field(default_factory=ObstacleMapConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    fence: FenceConfig = field(default_factory=FenceConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    comms: CommsConfig = field(default_factory=CommsConfig)
    algorithm: AlgorithmConfig = field(default_factory=AlgorithmConfig)
    run: RunConfig = field(default_factory=RunConfig)
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.run.control_rate_hz

    @property
    def frames(self) -> int:
        """Ticks in a run of `run.max_duration_s`: the last frame's index, the one every backend
        and report counts to (`max_duration_s / dt_s`, rounded)."""
        return int(round(self.run.max_duration_s / self.dt_s))

    @property
    def obstacle_parts(self) -> int:
        """Convex parts the sensor reads (a union counts its parts): the obstacle table's size."""
        return sum(len(o.parts) if o.kind == ObstacleKind.UNION else 1 for o in self.obstacles)

    @property
    def charted(self) -> tuple[int, ...]:
        """The indices in `obstacles` of the charted obstacles (`obstacle_map.charted`)."""
        c = self.obstacle_map.charted
        if c == "all":
            return tuple(range(len(self.obstacles)))
        if c == "none":
            return ()
        return tuple(c)

    @property
    def sensed_parts(self) -> int:
        """Readings per vehicle: the obstacles' convex parts, then the ground (always there)."""
        return self.obstacle_parts + 1
