"""The robustness envelope: [[grid]] sweeps (their expansion into samples, their validation),
the pose-noise scale, the per-cell statistics, report section and heat maps from synthetic
rows, and one tiny closed-loop grid on one worker."""

import json

import pytest

from mjdrift.analysis.envelope import FIGURE, grid_maps, markdown, plot_envelope
from mjdrift.analysis.sweep import (
    RESULTS,
    ResultsFile,
    Row,
    run_sweep,
    sample_sensing,
    sweep_difference,
    write_report,
)
from mjdrift.analysis.sweep_config import (
    SWEEPS_DIR,
    Sample,
    SweepConfigError,
    grid_cell,
    load_sweep_config,
    sweep_config_from_dict,
)


def _data(grids=None, **sections):
    data = {
        "schema_version": 1,
        "sweep": {"name": "grid", "seed": 2, "tasks": ["figure8"], "laps": 1,
                  "start": ["drift"]},
        "controller": {"name": "planner", "reference": "nearest"},
        "friction": [{"scale": [0.95, 1.05]}],
        "sensing": {"profile": "degraded"},
        "report": {"goal": 0.9},
        "grid": grids if grids is not None else [
            {"name": "dn", "x": "delay_ms", "delay_ms": [0.0, 30.0, 60.0],
             "y": "noise_scale", "noise_scale": [0.0, 2.0], "runs": 3},
            {"name": "fd", "x": "friction_scale", "friction_scale": [0.9, 1.1],
             "y": "delay_ms", "delay_ms": [10.0], "sensing": "ideal"}],
    }
    data.update(sections)
    return data


def test_the_shipped_envelope_expands_into_its_cells():
    config = load_sweep_config("envelope")  # by name: the shipped sweeps/envelope.toml
    assert config.source == str(SWEEPS_DIR / "envelope.toml")
    dn, fd = config.grids
    assert (dn.x, dn.y, fd.x, fd.y) == ("delay_ms", "noise_scale", "friction_scale", "delay_ms")
    assert dn.x_values == (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0)
    assert dn.y_values == (0.0, 0.5, 1.0, 1.5, 2.0)
    assert len(fd.x_values) == 11 and fd.x_values[0] == 0.9 and fd.x_values[-1] == 1.1
    assert config.runs == 35 * dn.runs + 77 * fd.runs
    samples = config.samples()
    cells: dict = {}
    for s in samples:
        g = dn if s.grid == "dn" or s.grid == dn.name else fd
        cells.setdefault((s.grid, getattr(s, g.x), getattr(s, g.y)), []).append(s)
    assert len(cells) == 35 + 77
    assert all(len(v) == (dn.runs if k[0] == dn.name else fd.runs) for k, v in cells.items())
    for s in samples:
        assert (s.task, s.laps, s.start, s.controller, s.reference, s.library) == \
            ("figure8", 5, "rest", "planner", "table", "nominal")
        if s.grid == dn.name:  # the grip jittered per run, a pose profile, its own seed
            assert 0.95 <= s.friction_scale <= 1.05 and s.sensing == "degraded" and s.noise
        else:  # the grip exactly the cell's, the true state
            assert s.friction_scale in fd.x_values and s.delay_ms in fd.y_values
            assert (s.sensing, s.noise, s.seed, s.noise_scale) == ("ideal", False, 0, 1.0)
    noisy = [s.seed for s in samples if s.noise]
    assert len(set(noisy)) == len(noisy)
    # The first rounds cover every cell once before any is run again.
    first = {(s.grid, s.delay_ms, s.noise_scale) for s in samples[:35]}
    assert len(first) == 35 and {s.grid for s in samples[:35]} == {dn.name}


def test_grid_samples_are_the_distributions_with_the_cells_values():
    config = sweep_config_from_dict(_data())
    plain = sweep_config_from_dict({k: v for k, v in _data().items() if k != "grid"})
    assert config.runs == 6 * 3 + 2
    order = [(grid_cell(config.grids, i)[0].name, grid_cell(config.grids, i)[1])
             for i in range(config.runs)]
    # Round 0: every cell of dn (y outer, x inner), then fd's; rounds 1-2: dn alone.
    assert order[:8] == [("dn", (0.0, 0.0)), ("dn", (30.0, 0.0)), ("dn", (60.0, 0.0)),
                         ("dn", (0.0, 2.0)), ("dn", (30.0, 2.0)), ("dn", (60.0, 2.0)),
                         ("fd", (0.9, 10.0)), ("fd", (1.1, 10.0))]
    assert order[8:] == order[:6] * 2
    for i, s in enumerate(config.samples()):
        p = plain.sample(i)
        assert (s.seed, s.start, s.task) == (p.seed if s.noise else 0, p.start, p.task)
        if s.grid == "dn":
            assert s.friction_scale == p.friction_scale  # not an axis: drawn as before
    assert config.samples(4) == config.samples()[:4]
    with pytest.raises(SweepConfigError, match="hold 20 runs, cannot run 21"):
        config.with_overrides(runs=21)
    with pytest.raises(IndexError):
        grid_cell(config.grids, 20)


def _grid(**change):
    base = {"name": "g", "x": "delay_ms", "delay_ms": [0.0, 20.0], "y": "noise_scale",
            "noise_scale": [0.0, 1.0]}
    base.update(change)
    return {k: v for k, v in base.items() if v is not None}


@pytest.mark.parametrize("grids, sections, message", [
    ([_grid(noise_scale=[0.0, -1.0])], {}, r"\[\[grid\]\] 'g' noise_scale\[1\]: must be "
                                           r"between 0.0 and 20.0, got -1"),
    ([_grid(noise_scale=[0.0, 25.0])], {}, r"noise_scale\[1\]: must be between"),
    ([_grid(noise_scale=[0.5, 0.5])], {}, "lists a value twice"),
    ([_grid(noise_scale="1")], {}, "must be a non-empty list of numbers"),
    ([_grid(x=None)], {}, r"'g' x: missing \(one of delay_ms"),
    ([_grid(x="speed")], {}, "x: must be one of delay_ms, noise_scale, friction_scale"),
    ([_grid(y="friction_scale")], {}, "'g' friction_scale: missing: the values of the y axis"),
    ([_grid(y="delay_ms")], {}, r"'g' y: the same parameter as x \('delay_ms'\)"),
    ([_grid(colour=1)], {}, r"\[\[grid\]\] 0.colour: unknown key"),
    ([_grid(runs=0)], {}, "'g' runs: must be a whole number >= 1"),
    ([_grid(sensing="sonar")], {}, "'g' sensing: must be one of"),
    ([_grid(friction_scale=[1.0])], {}, r"friction_scale \(a fixed value\): must be a finite"),
    ([_grid(name=None)], {}, r"\[\[grid\]\] 0 name: missing"),
    ([_grid(), _grid()], {}, r"\[\[grid\]\] 'g': appears twice"),
    ([], {}, "must be a non-empty array of tables"),
    ([_grid(sensing="ideal")], {}, "'g' noise_scale: scales the pose noise, but its runs may "
                                   "have sensing 'ideal'"),
    ([_grid()], {"sensing": {"profiles": {"ideal": 1, "degraded": 1}}}, "may have sensing "
                                                                        "'ideal'"),
    ([_grid()], {"sweep": {"name": "grid", "runs": 3, "tasks": ["figure8"]}},
     r"\[sweep\] runs: 3 but the \[\[grid\]\] cells hold 4 runs"),
    ([_grid()], {"case": [{"name": "a"}]}, "a sweep of \\[\\[case\\]\\] runs has no grid"),
])
def test_bad_grids_are_one_line_errors_naming_the_key(grids, sections, message):
    with pytest.raises(SweepConfigError, match=message) as err:
        sweep_config_from_dict(_data(grids, **sections), source="env.toml")
    assert "\n" not in str(err.value) and str(err.value).startswith("env.toml: ")


def test_a_noise_axis_needs_no_sensing_section_when_the_grid_names_a_profile():
    data = _data([_grid(sensing="mocap")])
    del data["sensing"]
    config = sweep_config_from_dict(data)
    assert {(s.sensing, s.noise) for s in config.samples()} == {("mocap", True)}
    data["noise"] = {"probability": 1.0}
    data["grid"] = [_grid()]
    assert {s.sensing for s in sweep_config_from_dict(data).samples()} == {"degraded"}


def test_noise_scale_scales_the_profiles_pose_noise():
    def sample(scale, sensing="degraded"):
        return Sample(index=0, name="s", task="figure8", laps=1, controller="planner",
                      reference="nearest", library="nominal", friction_scale=1.0,
                      delay_ms=None, noise=sensing != "ideal", seed=1, start="drift",
                      sensing=sensing, noise_scale=scale)

    assert sample_sensing(sample(1.0)) == "degraded"  # unscaled: the profile by name
    half = sample_sensing(sample(0.5))
    assert (half.name, half.pos_noise_std, half.yaw_noise_std) == ("degraded*0.5", 0.0025,
                                                                   0.005)
    assert (half.rate_hz, half.latency_ms, half.estimated) == (100.0, 0.0, True)
    zero = sample_sensing(sample(0.0, "mocap"))
    assert (zero.pos_noise_std, zero.yaw_noise_std, zero.latency_ms) == (0.0, 0.0, 5.0)
    with pytest.raises(ValueError, match="the true state"):
        sample_sensing(sample(2.0, "ideal"))
    # Rows written before the noise scale and the grids read as unscaled, no grid.
    old = sample(1.0).to_dict()
    del old["noise_scale"], old["grid"]
    assert Sample.from_dict(old) == sample(1.0)


def test_a_case_may_scale_its_noise():
    base = {"schema_version": 1, "sweep": {"name": "c", "tasks": ["figure8"]}}
    config = sweep_config_from_dict(base | {"case": [{"name": "n2", "noise": True,
                                                      "noise_scale": 2.0}]})
    assert (config.cases[0].sensing, config.cases[0].noise_scale) == ("degraded", 2.0)
    with pytest.raises(SweepConfigError, match="'quiet' noise_scale: scales the pose noise "
                                               "of a run without any"):
        sweep_config_from_dict(base | {"case": [{"name": "quiet", "noise_scale": 2.0}]})


def test_an_unknown_config_name_lists_the_shipped_ones():
    with pytest.raises(SweepConfigError, match=r"not found: envelop \(shipped, by name: "
                                               r"ablation, default, envelope, heldout, robustness"):
        load_sweep_config("envelop")


def test_another_grid_is_another_sweep():
    config = sweep_config_from_dict(_data())
    recorded = json.loads(json.dumps(config.to_dict()))
    assert sweep_difference(config, recorded) is None
    grids = _data()["grid"]
    grids[0]["runs"] = 4
    assert sweep_difference(sweep_config_from_dict(_data(grids)), recorded) == "grids"


def _rows(config, successes):
    """A row per sample, a success when ``successes(sample)``."""
    rows = []
    for s in config.samples():
        ok = successes(s)
        rows.append(Row(s.index, s.name, s, ok, None if ok else "left the task's box",
                        None, None, 1.0))
    return rows


def test_the_maps_count_each_cell_from_synthetic_rows(tmp_path):
    config = sweep_config_from_dict(_data())
    # dn: fails at 60 ms always, at 30 ms with noise x2 in 2 of 3 runs; fd: fails at 0.9.
    def ok(s):
        if s.grid == "fd":
            return s.friction_scale > 1.0
        if s.delay_ms == 60.0:
            return False
        return s.index not in (4, 12)  # two of the three runs of (30 ms, x2)
    rows = _rows(config, ok)
    dn, fd = grid_maps(config, rows)
    assert [[(c.successes, c.runs) for c in line] for line in dn.cells] == \
        [[(3, 3), (3, 3), (0, 3)], [(3, 3), (1, 3), (0, 3)]]
    assert [[(c.successes, c.runs) for c in line] for line in fd.cells] == [[(0, 1), (1, 1)]]
    assert (dn.successes, dn.runs, fd.successes, fd.runs) == (10, 18, 1, 2)
    # A partial sweep (the first round): one run per cell, the rest empty.
    first, _ = grid_maps(config, rows[:6])
    assert {c.runs for line in first.cells for c in line} == {1}
    text = "\n".join(markdown(config, rows))
    assert "| noise \\ delay | 0 | 30 | 60 |" in text
    assert "| 0 | 3/3 | 3/3 | 0/3 |" in text and "| 2 | 3/3 | 1/3 | 0/3 |" in text
    assert "| delay \\ friction | 0.90 | 1.10 |" in text and "| 10 | 0/1 | 1/1 |" in text
    assert "At the goal (90 %): 3 of 6 cells; noise 0: delay 0-30; noise 2: delay 0." in text
    assert "At the goal (90 %): 1 of 2 cells; delay 10: friction 1.10." in text
    assert "3 run(s) per cell; 10/18 successes" in text
    assert "1 run(s) per cell, sensing ideal; 1/2 successes" in text
    nowhere = "\n".join(markdown(config, _rows(config, lambda s: s.index == 7)))
    assert "At the goal (90 %): 0 of 6 cells (the best: 0/3 at delay 0, noise 0)." in nowhere
    assert "At the goal (90 %): 1 of 2 cells; delay 10: friction 1.10." in nowhere
    png = plot_envelope(config, rows, tmp_path / "e.png")
    import matplotlib.image

    image = matplotlib.image.imread(png)
    assert image.shape[0] > 300 and image.shape[1] > 600  # two panels side by side


def test_the_report_of_a_grid_sweep_embeds_the_heat_maps(tmp_path):
    config = sweep_config_from_dict(_data())
    rows = _rows(config, lambda s: s.delay_ms != 60.0)
    report = write_report(config, rows, tmp_path).read_text()
    assert (tmp_path / FIGURE).stat().st_size > 10_000
    assert not (tmp_path / "success.png").exists()  # no per-bin plot of a grid sweep
    assert report.count(f"![envelope]({FIGURE})") == 1 and "## Figures" not in report
    assert "## Per parameter bin" not in report and "## Envelope" in report
    assert "Grid `dn` (its values replace the sampled ones): delay_ms [0.0, 30.0, 60.0] x " \
           "noise_scale [0.0, 2.0], 3 run(s) per cell." in report
    assert "on (" in report and " x2 | drift |" in report  # a failure's noise and its scale


def test_a_tiny_grid_runs_closed_loop_on_one_worker(tmp_path):
    """Two cells (noise x0 and x2 at 20 ms), one lap each from a settled drift: the rows hold
    the cells, the runs saw the scaled noise, the report its map."""
    config = sweep_config_from_dict(_data([
        {"name": "tiny", "x": "delay_ms", "delay_ms": [20.0], "y": "noise_scale",
         "noise_scale": [0.0, 2.0]}], output={"save_runs": True}))
    outcome = run_sweep(config, tmp_path, workers=1)
    assert [(r.params.grid, r.params.delay_ms, r.params.noise_scale) for r in outcome.rows] == \
        [("tiny", 20.0, 0.0), ("tiny", 20.0, 2.0)]
    for row in outcome.rows:
        assert row.metrics is not None and row.metrics.laps_requested == 1
        sensing = json.loads((tmp_path / row.name / "summary.json").read_text())["config"][
            "sensing"]
        scale = row.params.noise_scale
        assert sensing["name"] == f"degraded*{scale:g}"
        assert sensing["pos_noise_std"] == pytest.approx(0.005 * scale)
    assert len(ResultsFile(tmp_path / RESULTS).read()) == 2
    report = write_report(config, outcome.rows, tmp_path).read_text()
    (gmap,) = grid_maps(config, outcome.rows)
    assert gmap.runs == 2 and "| noise \\ delay | 20 |" in report


def test_overwrite_deletes_the_heat_maps_too(tmp_path):
    from mjdrift.cli.sweep import SweepFolder

    config = sweep_config_from_dict(_data())
    write_report(config, _rows(config, lambda s: True), tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    folder = SweepFolder(tmp_path, config, overwrite=True)
    folder.check()
    with folder:
        assert sorted(p.name for p in tmp_path.iterdir()) == [".mjdrift.lock", "notes.txt"]


def test_the_spans_where_a_map_holds_join_neighbouring_cells():
    from mjdrift.analysis.envelope import _spans

    values = [0.9, 0.92, 0.94, 0.96, 0.98]
    assert _spans("friction_scale", values, [True, False, True, True, True]) == "0.90, 0.94-0.98"
    assert _spans("delay_ms", [0.0, 10.0], [False, False]) == "none"
