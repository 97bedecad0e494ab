"""References: the paper mission, generators, CSV trajectories and their errors."""

import math

import numpy as np
import pytest

from nmpc_offboard.errors import ConfigFileError, ParamsError
from nmpc_offboard.reference import (
    REFERENCE_NAMES,
    Reference,
    load_reference_csv,
    paper_mission,
    reference_from_name,
    step_reference,
)


def test_paper_mission_covers_the_disturbance_steps_and_every_move():
    ref = paper_mission()
    assert ref.duration_s >= 16.0
    assert 120 * 0.1 < ref.duration_s  # k = 80 and k = 120 at Ts = 0.1 s fall inside
    start, end = ref.sample([0.0, ref.duration_s])
    assert start == pytest.approx([0.0, 0.0, 0.0, 0.0])
    moved = end - start
    assert np.all(np.abs(moved) > 0.5)  # x, y, z and a heading turn
    # The vehicle holds still around the disturbance times (Figure 5).
    quiet = ref.sample(np.linspace(7.5, 13.5, 61))
    assert np.ptp(quiet, axis=0) == pytest.approx(np.zeros(4))


def test_blended_steps_are_continuous_and_reach_their_targets():
    ref = paper_mission(blend_s=1.0)
    t = np.arange(0.0, 20.0, 0.01)
    v = ref.sample(t)
    assert np.max(np.abs(np.diff(v, axis=0))) < 0.03  # no jump within 10 ms
    assert ref.sample([3.5])[0][0] == pytest.approx(1.0)  # x move done after its blend


def test_true_step_jumps_at_its_time():
    ref = step_reference("z", 0.5, t_step_s=1.0, duration_s=3.0, altitude_m=1.0)
    before, after = ref.sample([0.99, 1.0])
    assert before[2] == 1.0 and after[2] == 1.5


def test_window_has_horizon_plus_one_rows_and_holds_after_the_end():
    ref = paper_mission()
    w = ref.window(19.5, 0.1, 10)
    assert w.shape == (11, 4)
    assert np.allclose(w[-1], ref.sample([ref.duration_s])[0])
    assert np.allclose(ref.sample([100.0]), ref.sample([ref.duration_s]))


@pytest.mark.parametrize("name", REFERENCE_NAMES)
def test_every_named_reference_is_finite(name):
    ref = reference_from_name(name)
    v = ref.sample(np.linspace(0.0, ref.duration_s, 200))
    assert v.shape == (200, 4) and np.all(np.isfinite(v))
    assert ref.duration_s > 0


def test_fast_figure_eight_is_aggressive_and_sweeps_heading():
    ref = reference_from_name("figure8-fast")
    t = np.linspace(0.0, ref.duration_s, 2001)
    v = ref.sample(t)
    speed = np.hypot(np.gradient(v[:, 0], t), np.gradient(v[:, 1], t))
    assert speed.max() > 2.0
    assert np.ptp(v[:, 3]) > 2.0


def test_unknown_reference_name_lists_the_choices():
    with pytest.raises(ParamsError, match="figure8"):
        reference_from_name("spiral")


def write(tmp_path, text, name="ref.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_interpolates_linearly_and_holds_after_the_last_row(tmp_path):
    p = write(tmp_path, "t,x,y,z,psi\n# a helix turning twice\n0,0,0,1,0\n\n2,2,-2,3,12.0\n")
    ref = load_reference_csv(p)
    assert ref.duration_s == 2.0
    assert ref.sample([1.0])[0] == pytest.approx([1.0, -1.0, 2.0, 6.0])
    assert ref.sample([5.0])[0] == pytest.approx([2.0, -2.0, 3.0, 12.0])  # ψ beyond π kept


def test_csv_header_is_tolerant_of_spaces_and_case(tmp_path):
    ref = load_reference_csv(write(tmp_path, " T , X,y ,Z,Psi\n0,1,2,3,4\n"))
    assert ref.sample([0.0])[0] == pytest.approx([1, 2, 3, 4])


@pytest.mark.parametrize("text, line, fragment", [
    ("t,x,y,z,psi\n0,0,0,1,0\n1,0,zero,1,0\n", 3, "not a number"),
    ("t,x,y,z,psi\n0,0,0,1,0\n1,0,0,1\n", 3, "expected 5 values"),
    ("t,x,y,z,psi\n0,0,0,1,0\n0,1,1,1,0\n", 3, "must increase"),
    ("t,x,y,z,psi\n-1,0,0,1,0\n", 2, ">= 0"),
    ("t,x,y,z,psi\n0,0,0,nan,0\n", 2, "not finite"),
    ("time,x,y,z,yaw\n0,0,0,1,0\n", 1, "expected header"),
])
def test_malformed_csv_rows_name_their_line(tmp_path, text, line, fragment):
    with pytest.raises(ConfigFileError, match=fragment) as info:
        load_reference_csv(write(tmp_path, text))
    assert info.value.line == line
    assert f":{line}:" in str(info.value)


@pytest.mark.parametrize("text", ["", "t,x,y,z,psi\n", "# only a comment\n"])
def test_empty_csv_is_a_clear_error(tmp_path, text):
    with pytest.raises(ConfigFileError):
        load_reference_csv(write(tmp_path, text))


def test_missing_or_binary_csv_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigFileError, match="cannot read"):
        load_reference_csv(tmp_path / "absent.csv")
    p = tmp_path / "bin.csv"
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigFileError):
        load_reference_csv(p)


def test_table_reference_validates_shapes():
    with pytest.raises(ValueError):
        Reference.from_table("bad", np.array([0.0, 1.0]), np.zeros((3, 4)))
    assert math.isfinite(Reference.from_table("one", np.array([0.0]), np.ones((1, 4))).duration_s)


def test_ramped_figure_eight_starts_and_ends_at_rest_after_whole_laps():
    ref = reference_from_name("figure8-fast")
    assert ref.duration_s == pytest.approx(14.0)
    for t0 in (0.0, ref.duration_s - 0.01):
        a, b = ref.sample([t0, t0 + 0.01])
        assert np.linalg.norm(b[:2] - a[:2]) / 0.01 < 0.05  # ≈ 0 m/s at both ends
    assert ref.sample([ref.duration_s])[0] == pytest.approx([0.0, 0.0, 1.0, 0.0], abs=1e-9)
    t = np.linspace(0.0, ref.duration_s, 1401)
    assert np.max(np.abs(np.diff(ref.sample(t), axis=0))) < 0.03  # continuous


@pytest.mark.parametrize("blend_s", [1.0, 0.0])
def test_step_windows_equal_the_blend_of_every_event(blend_s):
    """The sampler skips the blend of events wholly before or after the window: the same values
    to the bit as blending every event at every sample, for windows all over the mission."""
    from nmpc_offboard.reference import StepEvent, minimum_jerk, step_sequence

    events = [StepEvent(0.0, 2, 1.0), StepEvent(2.0, 0, 1.0), StepEvent(4.0, 1, 1.0),
              StepEvent(6.0, 2, 2.0), StepEvent(14.0, 3, math.pi / 2)]
    ref = step_sequence("grid", (0.0, 0.0, 0.0, 0.0), events, 20.0, blend_s)

    def every_event(t):
        out, current = np.zeros((t.size, 4)), np.zeros(4)
        for ev in events:
            lag = t - ev.t_s
            frac = minimum_jerk(lag / blend_s) if blend_s > 0.0 else (lag >= 0.0).astype(float)
            out[:, ev.axis] += (ev.value - current[ev.axis]) * frac
            current[ev.axis] = ev.value
        return out

    for t0 in np.arange(-1.0, 22.0, 0.05):
        t = t0 + 0.1 * np.arange(11)
        assert np.array_equal(ref.sampler(t), every_event(t)), t0
