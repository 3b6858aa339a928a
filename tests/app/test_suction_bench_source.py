"""Issue 23 in `bench suction`: each row's mean and sd of the first path's distance to the
true source, and its column in the table."""

import pytest

import app.lab.suction_bench as suction_bench
from sim.trial import TrialMetrics


class _FakeTrial:
    """A trial whose metrics are given per seed: no simulation."""

    by_seed: dict = {}

    def __init__(self, config):
        self.config = config

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def run(self):
        px, mm = self.by_seed[self.config.seed]
        return TrialMetrics(injected_ml=50.0, removed_ml=45.0, ready_s=1.0, first_blood_s=0.1,
                            source_error_px=px, source_error_mm=mm)


def test_rows_average_the_source_error_over_the_trials_that_proposed(monkeypatch):
    monkeypatch.setattr(suction_bench, "Trial", _FakeTrial)
    _FakeTrial.by_seed = {0: (10.0, 3.0), 1: (30.0, 9.0), 2: (None, None)}
    result = suction_bench.run_suction_benchmark(3, ["paper"], injections=("top-left",))
    (row,) = result["rows"]
    assert row["source_error_mm"] == pytest.approx(6.0)  # (3 + 9) / 2; the third: no path
    assert row["source_error_mm_sd"] == pytest.approx(3.0)
    assert row["source_error_px"] == pytest.approx(20.0)
    assert row["source_error_px_sd"] == pytest.approx(10.0)
    assert [t["source_error_mm"] for t in result["trials"]] == [3.0, 9.0, None]
    text = suction_bench.table(result["rows"])
    header, line = text.splitlines()
    assert "source mm (px)" in header
    assert "6.0 +- 3.0 ( 20)" in line


def test_a_row_without_any_path_shows_a_dash(monkeypatch):
    monkeypatch.setattr(suction_bench, "Trial", _FakeTrial)
    _FakeTrial.by_seed = {0: (None, None)}
    result = suction_bench.run_suction_benchmark(1, ["paper"], injections=("bottom-left",))
    (row,) = result["rows"]
    assert row["source_error_mm"] is None and row["source_error_px_sd"] is None
    assert suction_bench.table(result["rows"]).splitlines()[1].split("|")[1].split()[-1] == "-"


def test_as_dict_keeps_its_keys_and_adds_the_source():
    before = {"liquid_suctioned_pct", "liquid_remaining_pct", "time_to_react_s",
              "time_to_execute_s", "max_penetration_mm", "path_length_mm", "executions",
              "injected_ml", "removed_ml", "remaining_ml", "aborted", "fault", "end_reason",
              "duration_s", "registration_error_mm", "registration_error_deg",
              "registration_within_s", "registration_holds"}
    d = TrialMetrics(source_error_px=4.0, source_error_mm=1.5, source_end_px=(3.0, 7.0)).as_dict()
    assert before <= set(d)
    assert (d["source_error_px"], d["source_error_mm"]) == (4.0, 1.5)
    # every value a number or None: the REST API's metrics schema takes nothing else
    assert all(v is None or isinstance(v, int | float | str | bool) for v in d.values())
