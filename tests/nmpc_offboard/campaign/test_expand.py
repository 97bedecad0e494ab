"""Expansion: seeds and draws come from the spec alone, and every run has a stable key."""

from __future__ import annotations

import dataclasses

from nmpc_offboard.campaign.expand import expand_runs
from nmpc_offboard.campaign.spec import spec_from_mapping
from nmpc_offboard.params import VehicleParams

SPEC = {
    "seed": 11, "seeds": 3, "scenarios": ["deterministic", "resistant"],
    "controllers": [{"name": "nmpc", "backend": "rti"}, {"name": "pid"}],
    "uncertainty": {"mass_kg": {"relative": 0.2}, "omega_max_rad_s": {"uniform": [380.0, 420.0]},
                    "friction_z_per_s": {"relative": 0.5}},
    "faults": [{"name": "none"},
               {"name": "one", "events": [{"t_s": {"uniform": [1.0, 2.0]}, "rotor": {"choice": [1, 2, 3, 4]},
                                           "fraction": {"uniform": [0.6, 1.0]}}]}],
}


def _runs(data: dict) -> list:
    return expand_runs(spec_from_mapping(data))


def test_cells_times_seeds_runs_replicate_by_replicate():
    runs = _runs(SPEC)
    assert len(runs) == 2 * 2 * 2 * 3
    assert [r.index for r in runs] == list(range(len(runs)))
    assert [r.cell for r in runs[:3]] == ["paper/deterministic/nmpc-rti/none", "paper/deterministic/pid/none",
                                          "paper/deterministic/nmpc-rti/one"]
    assert [r.replicate for r in runs[::8]] == [0, 1, 2]
    first = runs[:8]  # a prefix is a balanced campaign: every cell once
    assert len({r.cell for r in first}) == 8
    assert len({r.run_id for r in runs}) == len(runs)


def test_every_controller_flies_the_same_vehicles_faults_and_noise():
    runs = _runs(SPEC)
    by_replicate: dict[tuple, set] = {}
    for r in runs:
        key = (r.scenario, r.fault_schedule, r.replicate)
        by_replicate.setdefault(key, set()).add((r.seed, r.plant, r.faults))
    assert all(len(v) == 1 for v in by_replicate.values())
    assert len({r.seed for r in runs}) == 3  # one seed per replicate
    assert len({r.plant.mass_kg for r in runs}) == 3


def test_reordering_the_spec_keeps_each_runs_seed_draws_and_key():
    shuffled = {**SPEC, "controllers": SPEC["controllers"][::-1], "scenarios": SPEC["scenarios"][::-1],
                "uncertainty": dict(reversed(list(SPEC["uncertainty"].items())))}
    a = {r.run_id: r for r in _runs(SPEC)}
    b = {r.run_id: r for r in _runs(shuffled)}
    assert a.keys() == b.keys()
    for run_id, r in a.items():
        assert dataclasses.replace(b[run_id], index=r.index) == r


def test_adding_a_quantity_leaves_the_other_draws_alone():
    more = {**SPEC, "uncertainty": {**SPEC["uncertainty"], "inertia": {"relative": 0.1}}}
    a, b = _runs(SPEC), _runs(more)
    assert [r.plant.mass_kg for r in a] == [r.plant.mass_kg for r in b]
    assert [r.faults for r in a] == [r.faults for r in b]
    assert [r.run_id for r in a] != [r.run_id for r in b]  # they are other runs


def test_draws_land_in_the_plant_and_friction():
    runs = _runs(SPEC)
    nominal = VehicleParams()
    for r in runs:
        assert 0.8 * nominal.mass_kg <= r.plant.mass_kg <= 1.2 * nominal.mass_kg
        assert all(380.0 <= w <= 420.0 for w in r.plant.omega_max_rad_s)
        assert len(set(r.plant.omega_max_rad_s)) == 4  # each rotor drawn
        draws = dict(r.draws)
        assert draws["omega_max_rad_s"] == min(r.plant.omega_max_rad_s)
        if r.scenario == "deterministic":  # K_a^z = 0: a relative spread of nothing
            assert r.friction_per_s == (0.0, 0.0, 0.0)
        else:
            assert 0.5 * 4.36 <= r.friction_per_s[2] <= 1.5 * 4.36 and r.friction_per_s[0] == 2.91
        if r.fault_schedule == "one":
            (t, rotor, fraction), = r.faults
            assert 1.0 <= t <= 2.0 and rotor in (1, 2, 3, 4) and draws["fault_fraction"] == fraction
        else:
            assert r.faults == () and "fault_fraction" not in draws


def test_the_key_changes_with_anything_the_run_is():
    base = _runs(SPEC)[0]
    assert dataclasses.replace(base, index=99, campaign="renamed").run_id == base.run_id
    assert dataclasses.replace(base, seed=base.seed + 1).run_id != base.run_id
    assert dataclasses.replace(base, plant=base.plant.replace(mass_kg=0.5)).run_id != base.run_id
    assert dataclasses.replace(base, duration_s=1.0).run_id != base.run_id
