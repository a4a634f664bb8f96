"""Rebuilding valve tables from characterisation runs removes the valves' gain errors."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from plant_adapter.sim.characterise import characterisation_run, characterise_valve, describe
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.characterisation import isotonic_increasing, table_from_run
from service.core.errors import ParameterError
from service.core.presets import project_config
from service.core.types import Outcome
from service.runner import run_check

PS, PE, TS = 7.0e5, 1.013e5, 293.15


def test_isotonic_fit() -> None:
    np.testing.assert_allclose(isotonic_increasing([1, 3, 2, 4]), [1, 2.5, 2.5, 4])
    np.testing.assert_allclose(isotonic_increasing([3, 2, 1]), [2, 2, 2])
    y = np.sort(np.random.default_rng(1).normal(size=20))
    np.testing.assert_allclose(isotonic_increasing(y), y)


def test_table_from_a_noisy_run_matches_the_valve() -> None:
    cfg = reference_bench().valve_p.with_gain_error(0.03)
    u, p, q = characterisation_run(cfg, PS, PE, TS, repeats=4, seed=3)
    table = table_from_run(u, p, q)
    truth = np.asarray(characterise_valve(cfg, PS, PE, TS)["qm_kg_s"])
    assert table.qm_kg_s.shape == truth.shape
    assert np.all(np.diff(table.qm_kg_s, axis=0) >= 0)
    err = np.abs(table.qm_kg_s - truth)
    sigma_cell = (0.005 * np.abs(truth) + 2e-6) / np.sqrt(4)  # the meter's noise, 4 reads
    assert np.all(err <= 5.0 * sigma_cell)
    assert np.mean(err / sigma_cell) < 1.0
    # a run missing some cells still gives a full table
    keep = np.random.default_rng(4).random(u.size) > 0.3
    t2 = table_from_run(u[keep], p[keep], q[keep])
    assert t2.qm_kg_s.shape == truth.shape


def test_bad_runs_are_refused() -> None:
    with pytest.raises(ParameterError, match="equal length"):
        table_from_run([1.0, 2.0], [1e5], [0.0, 0.0])
    with pytest.raises(ParameterError, match="non-finite"):
        table_from_run([1.0, 2.0], [1e5, 2e5], [0.0, float("nan")])
    with pytest.raises(ParameterError, match="at least 2"):
        table_from_run([1.0, 1.0], [1e5, 2e5], [0.0, 0.0])


def test_rebuilt_tables_remove_the_valve_ratio_bias() -> None:
    plant = reference_bench().with_valve_gain_errors(p=0.03, n=-0.03)
    nominal_desc = describe(plant)  # tables of the catalogue valves: biased estimate
    rebuilt = copy.deepcopy(nominal_desc)
    for side, valve in (("p", plant.valve_p), ("n", plant.valve_n)):
        u, p, q = characterisation_run(valve, PS, PE, TS, repeats=3, seed=7)
        rebuilt["valves"][side]["table"] = table_from_run(u, p, q).to_dict()
    errs = {}
    for name, desc in (("catalogue", nominal_desc), ("rebuilt", rebuilt)):
        link = SimLink(plant, y0=0.006, seed=5, description=desc)
        rep = run_check(link, project_config(), "self_check", "t")
        assert rep.outcome is Outcome.OK and rep.y_hat_m is not None
        errs[name] = abs(rep.y_hat_m - link.true_y)
    assert errs["catalogue"] > 0.5e-3
    assert errs["rebuilt"] < 0.15e-3


def test_cli_run_table_and_service_settings(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from service.cli import main
    from service.core.params import actuator_from_description
    from service.settings import Settings

    for side, err in (("p", 0.02), ("n", -0.01)):
        rc = main(["characterise", "run", "--valve", side, "--gain-error", str(err),
                   "--out", str(tmp_path / f"run_{side}.csv")])  # fmt: skip
        assert rc == 0
    out = tmp_path / "tables.toml"
    assert main(["characterise", "table", "--aid", "press-7", "--run-p",
                 str(tmp_path / "run_p.csv"), "--run-n", str(tmp_path / "run_n.csv"),
                 "--out", str(out)]) == 0  # fmt: skip
    settings = Settings.load(out)  # the snippet is a settings file of its own
    desc = settings.actuators.description_for("press-7", describe(reference_bench()))
    assert settings.actuators.description_for("other", {"aid": "other"}) == {"aid": "other"}
    params = actuator_from_description(desc)
    truth = np.asarray(
        characterise_valve(reference_bench().valve_p.with_gain_error(0.02), PS, PE, TS)["qm_kg_s"]
    )
    q = params.valve_p.table.qm_kg_s
    assert np.max(np.abs(q - truth)) < 0.02 * np.max(np.abs(truth))
    (tmp_path / "bad.csv").write_text("u_v,p_pa,qm_kg_s\n1,2,oops\n")
    assert main(["characterise", "table", "--aid", "x", "--run-p", str(tmp_path / "bad.csv"),
                 "--run-n", str(tmp_path / "bad.csv"), "--out", str(out)]) == 2  # fmt: skip
