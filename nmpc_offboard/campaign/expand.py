"""From a campaign spec to its runs: every draw made, every seed fixed, every run keyed.

A run's seed and its draws are a pure function of the campaign seed and of the run's replicate
number, never of the worker that flies it or of the order runs finish in, so a campaign gives
the same table serially and on any number of workers. Replicate r of every cell flies the same
drawn vehicle with the same noise seed (common random numbers): a difference between two
controllers, scenarios or fault schedules is then theirs, not the luck of the draws; the runs
inside a cell (different replicates) are independent. Each quantity draws from its own stream
(keyed by its name, a fault schedule's by the schedule's name), so adding an uncertain quantity
to a spec leaves the draws of the others unchanged.

The run's key (:attr:`RunSpec.run_id`) hashes its full, concrete description: ``--resume``
finds the runs already in the output by it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmpc_offboard.campaign.distributions import Distribution
from nmpc_offboard.campaign.spec import (
    CampaignSpec,
    ControllerSpec,
    FaultSchedule,
    LinkSpec,
    Mission,
    SuccessCriteria,
)
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.sim.closed_loop import Scenario

RUN_ID_HEX = 16
INERTIA_FIELDS = ("ixx_kg_m2", "iyy_kg_m2", "izz_kg_m2")


@dataclass(frozen=True)
class RunSpec:
    """One flight of a campaign, fully concrete (what a worker needs, nothing else).

    Attributes
    ----------
    index : position in the campaign's expansion (the row order of the table).
    campaign : the campaign's name.
    replicate : 0..seeds-1 inside its cell.
    seed : the run's seed (process noise; the stub's seed in a ``sitl`` run).
    kind : "simulate" or "sitl".
    mission, scenario, controller, fault_schedule : the cell.
    faults : the drawn motor faults (t_s, rotor 1..4, remaining fraction), by time.
    plant : the true vehicle (the controllers fly the nominal one, VehicleParams()).
    friction_per_s : the plant's K_a (x, y, z), 1/s: the scenario's unless drawn.
    draws : (quantity, value) of everything drawn, for the plots over the spread.
    duration_s : flight time (None: the mission's).
    ts_s : control period.
    success : the criteria the run is judged by.
    link : link faults of a ``sitl`` run (None for ``simulate``).
    timeout_s : bound on a ``sitl`` flight's wall time.
    """

    index: int
    campaign: str
    replicate: int
    seed: int
    kind: str
    mission: Mission
    scenario: str
    controller: ControllerSpec
    fault_schedule: str
    faults: tuple[tuple[float, int, float], ...]
    plant: VehicleParams
    friction_per_s: tuple[float, float, float]
    draws: tuple[tuple[str, float], ...]
    duration_s: float | None
    ts_s: float
    success: SuccessCriteria
    link: LinkSpec | None = None
    timeout_s: float = 300.0

    @property
    def cell(self) -> str:
        """``mission/scenario/controller/faults``: the group a run is summarised in."""
        return f"{self.mission.name}/{self.scenario}/{self.controller.label}/{self.fault_schedule}"

    def describe(self) -> dict[str, Any]:
        """The run as plain data (JSON-serialisable): what its key hashes and its row carries."""
        return {
            "kind": self.kind, "mission": self.mission.key(), "scenario": self.scenario,
            "controller": dataclasses.asdict(self.controller), "fault_schedule": self.fault_schedule,
            "faults": [list(f) for f in self.faults], "plant": self.plant.to_dict(),
            "friction_per_s": list(self.friction_per_s), "replicate": self.replicate,
            "seed": self.seed, "duration_s": self.duration_s, "ts_s": self.ts_s,
            "success": dataclasses.asdict(self.success),
            "link": None if self.link is None else dataclasses.asdict(self.link),
            "timeout_s": self.timeout_s if self.kind == "sitl" else None,
        }

    @property
    def run_id(self) -> str:
        """Hash of :meth:`describe` (not of the index or the campaign's name: a reordered or
        renamed spec still finds its runs)."""
        text = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:RUN_ID_HEX]


def expand_runs(spec: CampaignSpec) -> list[RunSpec]:
    """Every run of ``spec``, replicate by replicate: replicate 0 of every cell (missions,
    scenarios, fault schedules, controllers), then replicate 1, ... Runs are submitted in this
    order, so a campaign stopped early holds about as many runs of each cell: any prefix of
    the table is a balanced, smaller campaign."""
    runs: list[RunSpec] = []
    for replicate in range(spec.seeds):
        for mission in spec.missions:
            for scenario in spec.scenarios:
                base = Scenario.from_name(scenario).friction_per_s
                for schedule in spec.faults:
                    seed, plant, friction, faults, drawn = _draw_run(spec, schedule, base, replicate)
                    first = len(runs)
                    runs.extend(RunSpec(
                        index=first + i, campaign=spec.name, replicate=replicate, seed=seed,
                        kind=spec.kind, mission=mission, scenario=scenario, controller=controller,
                        fault_schedule=schedule.name, faults=faults, plant=plant,
                        friction_per_s=friction, draws=drawn, duration_s=spec.duration_s,
                        ts_s=spec.ts_s, success=spec.success,
                        link=spec.sitl.link if spec.kind == "sitl" else None,
                        timeout_s=spec.sitl.timeout_s) for i, controller in enumerate(spec.controllers))
    return runs


def _draw_run(spec: CampaignSpec, schedule: FaultSchedule, scenario_friction: tuple[float, float, float],
              replicate: int) -> tuple:
    """(seed, plant, friction, faults, draws) of one replicate, shared by every controller."""
    seed = run_seed(spec.seed, replicate)
    plant, friction, draws = draw_plant(spec.uncertainty, seed, scenario_friction)
    faults = draw_faults(schedule, seed)
    if faults:
        draws = (*draws, ("fault_fraction", min(f[2] for f in faults)))
    return seed, plant, friction, faults, draws


def run_seed(campaign_seed: int, replicate: int) -> int:
    """The 63-bit seed of replicate ``replicate`` (see the module docstring)."""
    text = json.dumps([campaign_seed, replicate])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") >> 1


def _stream(seed: int, name: str) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def draw_plant(uncertainty: tuple[Distribution, ...], seed: int,
               scenario_friction: tuple[float, float, float]
               ) -> tuple[VehicleParams, tuple[float, float, float], tuple[tuple[str, float], ...]]:
    """The true vehicle and friction of one run, and the values drawn."""
    nominal = VehicleParams()
    changes: dict[str, Any] = {}
    fx, _, fz = scenario_friction
    friction = list(scenario_friction)
    draws: list[tuple[str, float]] = []
    for dist in uncertainty:
        key = dist.field.removeprefix("uncertainty.")
        rng = _stream(seed, key)
        if key == "omega_max_rad_s":
            speeds = tuple(dist.draw(rng, nominal.omega_max_rad_s[i]) for i in range(4))
            changes[key] = speeds
            draws.append((key, min(speeds)))
            continue
        if key == "friction_xy_per_s":
            value = dist.draw(rng, fx)
            friction[0] = friction[1] = value
        elif key == "friction_z_per_s":
            value = dist.draw(rng, fz)
            friction[2] = value
        elif key == "inertia":
            value = dist.draw(rng, 1.0)
            changes.update({f: getattr(nominal, f) * value for f in INERTIA_FIELDS})
        else:
            value = dist.draw(rng, float(getattr(nominal, key)))
            changes[key] = value
        draws.append((key, value))
    plant = nominal.replace(**changes) if changes else nominal
    return plant, (friction[0], friction[1], friction[2]), tuple(draws)


def draw_faults(schedule: FaultSchedule, seed: int) -> tuple[tuple[float, int, float], ...]:
    """The motor faults of one run, by time."""
    rng = _stream(seed, f"faults/{schedule.name}")
    out = [(ev.t_s.draw(rng), int(ev.rotor.draw(rng)), ev.fraction.draw(rng)) for ev in schedule.events]
    return tuple(sorted(out, key=lambda f: f[0]))
