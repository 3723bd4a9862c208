"""The benchmarks' bookkeeping: the label-efficiency campaign's protocol and claims table,
the select-modes table, the spconv baseline, the GPU check."""

import json

import pytest

from benchmarks import label_efficiency
from benchmarks.budget_curve import curve_cells
from benchmarks.claims import MEASURE
from benchmarks.label_claims import README_END, README_START, write_claims
from benchmarks.label_efficiency import PRESETS, experiments
from pcal.experiments import Cell, Experiment, Run, RunResult, parse_cells
from pcal.experiments.runner import planned_steps


@pytest.fixture(scope="module")
def fair(tmp_path_factory):
    """The fair preset's experiments, on a converted stand-in for every task's data (the
    simulated data's scan counts: 48 target and 56 source train scans)."""
    from tests.helpers import small_dataset

    root = tmp_path_factory.mktemp("fair")
    data = small_dataset(root / "d", 200, sequences=tuple(f"{i:02d}" for i in range(3)))
    made = experiments("fair", root / "work", root / "results", "cpu",
                       list(PRESETS["fair"].stages))
    return made, data


def _steps(exp, cell, monkeypatch, data):
    """Optimizer steps of ``cell`` with 48 target train scans."""
    from dataclasses import replace

    monkeypatch.setattr("pcal.datasets.unified.UnifiedDataset.scan_ids",
                        lambda self, split=None: [f"00/{i:06d}" for i in range(48)])
    return planned_steps(replace(exp, target=data, source=data), Run(0, Cell.parse(cell)))


def test_the_fair_protocol_gives_active_cells_target_onlys_steps(fair, monkeypatch):
    made, data = fair
    first = made[0]
    assert [e.out.parent.name for e in made[:12:3]] == [
        "synthetic-kitti64", "synthetic-poss40", "kitti64-nuscenes32", "nuscenes32-kitti64"]
    equal = _steps(first, "target-only", monkeypatch, data)
    assert _steps(first, "target-only+long", monkeypatch, data) == 2 * equal
    for cell in ("al-vcd", "asfda-random", "ada-vcd"):
        assert _steps(first, cell, monkeypatch, data) == equal
        cfg = first.train_config(Run(0, Cell.parse(cell)))
        rounds = [e for e in range(cfg.num_epochs) if cfg.round_at(e)]
        assert rounds == [0, 3, 6, 9, 12]  # the official spacing, in the first quarter
    asfda = first.train_config(Run(0, Cell.parse("asfda-vcd")))
    rule = first.train_config(Run(0, Cell.parse("asfda-vcd+official-lr")))
    al = first.train_config(Run(0, Cell.parse("al-vcd")))
    assert rule.peak_lr() == al.peak_lr() == pytest.approx(10 * asfda.peak_lr())
    assert (asfda.loss.over, asfda.selection.mode, asfda.model.outputs) == (
        "voxels", "online", "k+1")  # the official recipe underneath


def _write(results, task, cell, seed, miou, start_miou=None, labelled_share=None):
    path = results / "base" / task / cell / f"seed{seed}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    RunResult(cell=cell, seed=seed, val_miou=miou, curve=[miou], loss_curve=[1.0], epochs=1,
              steps=1, seconds=1.0, threads=[1], config={}, start_miou=start_miou,
              labelled_share=labelled_share).write(path)


def test_the_budget_claims_give_voxels_and_points_for_90_percent(tmp_path):
    results = tmp_path / "results"
    for seed in range(3):
        _write(results, "synthetic-kitti64", "target-only", seed, 0.50)
        for cell, miou, points in (("al-vcd", 0.30, 0.0004), ("al-vcd@20", 0.40, 0.0016),
                                   ("al-vcd@80", 0.48 + 0.001 * seed, 0.0064)):
            _write(results, "synthetic-kitti64", cell, seed, miou, labelled_share=points)
    readme = tmp_path / "README.md"
    readme.write_text(f"{README_START}\n{README_END}\n")
    _write(results, "synthetic-kitti64", "al-random", 0, 0.2, labelled_share=0.0004)
    _write(results, "synthetic-kitti64", "al-random@20", 0, 0.3, labelled_share=0.0016)
    claims = {c.claim: c for c in write_claims(results, readme)}
    assert "| voxels per scan for 90% of Target-only, AL-random | 5 | -: inconclusive " \
        "(fewer than two seeds reach 90%; 1 seed never) |" in readme.read_text()
    voxels = claims["voxels per scan for 90% of Target-only, AL-vcd"]
    points = claims["% of points labelled for 90% of Target-only, AL-vcd"]
    assert 20 < voxels.value.mean < 80 and voxels.verdict == "not reproduced"
    assert 0.16 < points.value.mean < 0.64 and points.verdict == "not reproduced"
    assert points.value.mean == pytest.approx(voxels.value.mean * 0.008, rel=1e-6)
    at_20 = claims["VCD above Random, AL, 20 voxels/scan (points)"]  # seed 0 has both
    assert at_20.value.n == 1 and at_20.value.mean == pytest.approx(10.0)
    assert "VCD above Random, AL, 80 voxels/scan (points)" not in claims  # Random: no @80


def test_a_budget_claim_is_reproduced_only_where_its_interval_lies_at_the_papers_budget():
    from benchmarks.label_claims import within
    from pcal.stats import Interval

    assert within(Interval(5.0, 5.0, 5.0, 3), 5, 0) == "reproduced"  # every seed at 5
    assert within(Interval(7.2, -20.4, 34.7, 2), 5, 0) == "inconclusive"  # holds 5
    assert within(Interval(30.0, 20.0, 40.0, 3), 5, 1) == "not reproduced (1 seed never)"
    assert within(Interval(5.0, 5.0, 5.0, 1), 5, 2).startswith("inconclusive (fewer than two")


def test_the_claims_table_gives_each_claim_a_verdict(tmp_path):
    results = tmp_path / "results"
    figures = {"source-only": 0.30, "target-only": 0.60, "target-only+long": 0.62,
               "al-vcd": 0.35, "al-random": 0.36, "asfda-vcd": 0.50, "asfda-random": 0.45,
               "ada-vcd": 0.55, "ada-random": 0.50, "asfda-vcd+official-lr": 0.2}
    for cell, miou in figures.items():
        for seed in range(3):
            start = figures["source-only"] + 0.01 * seed if cell.startswith(("asfda", "ada")) \
                else None
            _write(results, "synthetic-kitti64", cell, seed, miou + 0.01 * seed
                   + (0.02 * seed if cell == "al-vcd" else 0), start)
    _write(results, "synthetic-kitti64", "source-only", 1, 0.45)  # made again since: ASFDA's
    # claim stays with the model each run started from
    for scale, share in (("many", 0.9), ("many-48", 0.6)):
        for seed in range(3):
            for cell, miou in (("target-only", 0.5), ("al-vcd", 0.5 * share + 0.01 * seed)):
                path = results / scale / "synthetic-kitti64" / cell / f"seed{seed}.json"
                path.parent.mkdir(parents=True, exist_ok=True)
                RunResult(cell=cell, seed=seed, val_miou=miou, curve=[miou], loss_curve=[1.0],
                          epochs=1, steps=1, seconds=1.0, threads=[1], config={}).write(path)
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{README_START}\nstale claims\n{README_END}\nafter\n")
    write_claims(results, readme, ("base/synthetic-kitti64", "base/synthetic-poss40"))
    text = (tmp_path / "results.md").read_text()
    assert "| ASFDA above Source-only (VCD, points) | synthetic->kitti64 | > 0 | 20.0 [20.0, " \
           "20.0] | reproduced |" in text
    assert "| VCD above Random, AL, 5 voxels/scan (points) | synthetic->kitti64 | > 0 | 1.0 " \
           "[-4.0, 6.0] | inconclusive |" in text
    assert "| AL-VCD, % of Target-only (equal steps) | synthetic->kitti64 | 79-98% |" in text
    assert "not reproduced |" in text.split("| AL-VCD, % of Target-only")[1].splitlines()[0]
    assert "ASFDA-VCD: fine-tuning rate minus the official rule (points)" in text
    copied = readme.read_text()
    assert copied.startswith("intro\n") and copied.endswith(f"{README_END}\nafter\n")
    assert "stale claims" not in copied
    # a column per task: poss40's not run yet
    assert "| ADA above ASFDA (VCD, points) | > 0 | 5.0 [5.0, 5.0]: reproduced | - |" in copied
    assert "| ASFDA above Source-only (VCD, points) | synthetic->poss40 | > 0 | - | not run " \
           "yet |" in text
    assert "| AL-VCD % of Target-only: 480 minus 48 target scans (points of %) | " \
           "synthetic->kitti64 | > 0 | 30.0 [30.0, 30.0] | reproduced |" in text
    assert "synthetic->kitti64 (many-48)" in text  # its own rows, at its own scale
    cells = text.split("## The cells, task by task")[1].split("### synthetic->kitti64\n")[1]
    assert "| Target-only | 3 | 61.0 [58.5, 63.5] | 100 [100, 100] | 97 [97, 97] | - |" in cells
    summary = " ".join(copied.split("| claim |")[0].split())  # the verdicts counted
    assert "Of 12 tests (a claim on one task), at this scale: reproduced 9, not reproduced 2, " \
           "inconclusive 1" in summary
    assert "Not reproduced (k of n): AL-VCD, % of Target-only (2 of 3)." in summary
    doc = json.loads((tmp_path / "results.json").read_text())
    assert {c["verdict"] for c in doc} >= {"reproduced", "not reproduced", "inconclusive"}


def test_the_report_names_a_seed_whose_runs_started_from_two_source_models(tmp_path):
    from benchmarks.label_claims import load_tables, start_models_note

    results = tmp_path / "results"
    for cell, start in (("asfda-vcd", 0.256), ("ada-vcd", 0.256), ("asfda-vcd@20", 0.245)):
        _write(results, "synthetic-kitti64", cell, 0, 0.3, start_miou=start)
        _write(results, "synthetic-kitti64", cell, 1, 0.3, start_miou=0.27)
    note = start_models_note(load_tables(results))
    assert "base/synthetic-kitti64 seed 0 (24.5 and 25.6)" in note and "seed 1" not in note
    assert start_models_note({}) == ""


def _curve(tmp_path, seed: int = 0) -> Experiment:
    """The budget curve's stage of synthetic->kitti64 at ``seed``, its results in
    ``tmp_path/results/base``."""
    return Experiment("syn2kitti", target=tmp_path / "t", source=tmp_path / "s",
                      out=tmp_path / "out", seeds=(seed,),
                      cells=tuple(parse_cells(label_efficiency.BUDGET_CELLS)),
                      results=tmp_path / "results" / "base" / "synthetic-kitti64")


def test_a_budget_curve_stops_past_90_percent_and_goes_on_where_80_stays_below(tmp_path):
    for cell, miou in (("target-only", 0.50), ("al-vcd", 0.30), ("al-vcd@20", 0.46),
                       ("al-random", 0.20), ("al-random@80", 0.40), ("asfda-vcd", 0.45)):
        _write(tmp_path / "results", "synthetic-kitti64", cell, 0, miou)
    names = [c.name for c in curve_cells(_curve(tmp_path)).cells]
    assert names == ["al-entropy", "asfda-entropy", "al-vcd@20", "al-random@20",
                     "asfda-random@20", "al-random@80", "asfda-random@80", "al-random@160"]
    # AL-VCD passed 90% at 20 (92%), ASFDA-VCD at 5 (exactly 90%): their higher budgets go;
    # AL-Random stays at 80% with 80 voxels per scan: it goes on to 160
    assert len(curve_cells(_curve(tmp_path, seed=1)).cells) == 10  # no Target-only: all


def test_a_budget_curve_runs_one_cell_at_a_time_choosing_each_from_what_ran(tmp_path,
                                                                           monkeypatch):
    results = tmp_path / "results"
    _write(results, "synthetic-kitti64", "target-only", 0, 0.50)
    made = {"al-vcd@20": 0.46, "al-vcd@160": 0.5}  # the rest below 90%
    ran = []

    def fake_run(experiment, deadline, on_event):
        (cell,) = experiment.cells
        ran.append(cell.name)
        miou = made.get(cell.name, 0.30)
        RunResult(cell=cell.name, seed=0, val_miou=miou, curve=[miou], loss_curve=[1.0],
                  epochs=1, steps=1, seconds=1.0, threads=[1],
                  config=experiment.train_config(Run(0, cell)).to_dict()).write(
            experiment.result_path(Run(0, cell)))

    monkeypatch.setattr(label_efficiency, "run_experiment", fake_run)
    stage = next(s for s in PRESETS["fair"].stages if s.name == "budget curve")
    label_efficiency.run_stage_experiment(stage, _curve(tmp_path), 0.0, print)
    assert ran == ["al-entropy", "asfda-entropy", "al-vcd@20", "al-random@20",
                   "asfda-vcd@20", "asfda-random@20", "al-random@80", "asfda-vcd@80",
                   "asfda-random@80", "al-random@160", "asfda-vcd@160", "asfda-random@160"]


@pytest.mark.slow
def test_a_campaign_stopped_out_of_time_resumes_and_skips_what_is_done(tmp_path, monkeypatch,
                                                                       capsys):
    argv = ["label_efficiency", "--preset", "tiny", "--stages", "1", "--seeds", "0",
            "--cells", "source-only,asfda-vcd", "--threads", "1", "--work",
            str(tmp_path / "work"), "--results", str(tmp_path / "results")]

    def invoke(*extra):
        monkeypatch.setattr("sys.argv", argv + list(extra))
        label_efficiency.main()
        return capsys.readouterr().out

    assert "out of time" in invoke("--minutes", "0")  # after Source-only's first epoch
    assert not list((tmp_path / "results").rglob("seed0.json"))
    planned = invoke("--pending")  # no run finished yet: the minutes from a timed step
    assert "2 runs to do" in planned and "min, from a timed step)" in planned
    invoke()
    made = sorted(p.parent.name for p in (tmp_path / "results").rglob("seed0.json"))
    assert made == ["asfda-vcd", "source-only"]
    assert "0 runs to do" in invoke()


def test_select_modes_overlap_and_table():
    from benchmarks.select_modes import markdown as modes_markdown
    from benchmarks.select_modes import overlap

    assert overlap({1, 2, 3}, {2, 3, 4}) == 0.5 and overlap(set(), set()) == 0
    cell = {"val_miou": {"eval": 0.1, "online": 0.12}, "queried": 20, "shared": 2,
            "overlap": 2 / 38, "round_1_overlap": 0.25}
    text = modes_markdown({0: {"AL-vcd": cell, "ASFDA-vcd": cell}}, "cmd")
    assert "| AL-vcd | 0 | 20 | 2 | 5.3% | 25.0% | 10.0 | 12.0 |" in text
    assert "Mean overlap ASFDA-vcd: 5.3%." in text


def test_the_cpu_name_tells_apart_two_generations_of_one_model_name(tmp_path):
    from pcal.threads import cpu_name

    cpuinfo = tmp_path / "cpuinfo"
    block = "processor\t: {n}\ncpu family\t: {family}\nmodel\t\t: 2\nmodel name\t: AMD EPYC\n"
    cpuinfo.write_text(block.format(n=0, family=26) + "\n" + block.format(n=1, family=25))
    assert cpu_name(cpuinfo) == "AMD EPYC (family 26, model 2)"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Some CPU\n")
    assert cpu_name(cpuinfo) == "Some CPU"


def test_the_spconv_baseline_has_pcals_layout():
    from benchmarks import spconv_minkunet
    from pcal.nn import build_network

    if spconv_minkunet.available() is not None:
        pytest.skip(spconv_minkunet.available())
    for width in (0.25, 1.0):
        ours = build_network("minkunet", 4, 19, width)
        theirs = spconv_minkunet.build(4, 19, width)
        assert sum(p.numel() for p in ours.parameters()) == \
            sum(p.numel() for p in theirs.parameters())


def test_the_gpu_check_stops_at_once_without_a_gpu(tmp_path):
    import shutil
    import subprocess

    from tests.helpers import REPO

    if shutil.which("nvidia-smi"):
        pytest.skip("an NVIDIA GPU is here: the check would run")
    result = subprocess.run(["bash", "benchmarks/gpu_check.sh"], cwd=REPO, timeout=60,
                            capture_output=True, text=True, env={"PATH": "/usr/bin:/bin",
                                                                "OUT": str(tmp_path)})
    assert result.returncode == 3 and "no NVIDIA GPU here" in result.stderr
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_table_4_gives_each_backbone_its_claims_classes_and_budget(tmp_path):
    results = tmp_path / "results"
    figures = {"minkunet": {"target-only": 0.60, "al-random@10": 0.40, "al-vcd@10": 0.54,
                            "al-vcd@20": 0.58},
               "salsanext": {"target-only": 0.50, "al-random@10": 0.36, "al-vcd@10": 0.38,
                             "al-vcd@20": 0.44}}
    for model, cells in figures.items():
        for cell, miou in cells.items():
            for seed in range(3):
                path = results / model / "synthetic-poss40" / cell / f"seed{seed}.json"
                path.parent.mkdir(parents=True, exist_ok=True)
                value = miou + 0.01 * seed * (cell == "al-vcd@10")
                RunResult(cell=cell, seed=seed, val_miou=value, curve=[value],
                          loss_curve=[1.0], epochs=1, steps=1, seconds=1.0, threads=[1],
                          config={}, class_iou={"car": value, "pole": None}).write(path)
    readme = tmp_path / "README.md"
    readme.write_text(f"{README_START}\n{README_END}\n<!-- table 4: start -->\nold\n"
                      "<!-- table 4: end -->\n")
    claims = write_claims(results, readme, ("minkunet/synthetic-poss40",
                                            "salsanext/synthetic-poss40",
                                            "polarnet/synthetic-poss40"))
    rows = {(c.claim, c.task): c for c in claims}
    vcd = rows["VCD above Random, AL, 10 voxels/scan (points)", "synthetic->poss40 (MinkUNet)"]
    assert vcd.verdict == "reproduced" and vcd.value.mean == pytest.approx(15.0)
    lead = rows["AL-VCD@10 % of Target-only: MinkUNet minus this backbone (points of %)",
                "synthetic->poss40 (SalsaNext)"]
    assert lead.verdict == "reproduced" and lead.value.mean == pytest.approx(
        100 * 0.55 / 0.6 - 100 * 0.39 / 0.5)
    # MinkUNet reaches 85% at 10 voxels per scan (91%); SalsaNext at neither 10 nor 20 (88%)
    budget = rows["AL-VCD voxels per scan for 85% of Target-only",
                  "synthetic->poss40 (MinkUNet)"]
    assert budget.value.mean == 10
    salsanext = rows["AL-VCD voxels per scan for 85% of Target-only",
                     "synthetic->poss40 (SalsaNext)"]  # 76-80% at 10, 88% at 20
    assert 10 < salsanext.value.mean < 20 and salsanext.verdict == MEASURE
    assert rows["VCD above Random, AL, 10 voxels/scan (points)",
                "synthetic->poss40 (PolarNet)"].verdict == "not run yet"
    report = (tmp_path / "results.md").read_text()
    assert "| backbone | cell | seeds | car | pole | mIoU |" in report
    assert "| MinkUNet | AL-vcd@10 | 3 | 55.0 | - | 55.0 |" in report
    copied = readme.read_text()
    assert "old" not in copied and "| SalsaNext | 50.0 [50.0, 50.0] | 36.0 [36.0, 36.0] |" \
        in copied
    assert "| 88 [88, 88] |" in copied.split("| SalsaNext |")[1]  # AL-VCD@20: 0.44 / 0.50
    assert "(MinkUNet)" not in copied.split(README_END)[0]  # not in the claims' columns


def test_the_models_table_has_every_network_with_its_step():
    from benchmarks.models_table import table
    from pcal.nn import MODELS

    steps = {"cells": [{"scan": "real SemanticKITTI, 0.05 m", "width": 0.25,
                        "seconds": {"pcal-compiled 1 thr": 1.234, "salsanext 2 thr": 0.3}}]}
    rows = table(steps).splitlines()[2:]
    assert [row.split("`")[1] for row in rows] == list(MODELS)
    assert rows[0].endswith("| 1.23 s / - |") and rows[2].endswith("| - / 0.30 s |")
    assert "range image, 64 x 1024" in rows[2] and "480 x 360 x 32" in rows[3]


def test_table_4s_stages_train_each_backbone_on_the_base_data(fair):
    made, _ = fair
    table4 = {e.out.parents[1].name: e for e in made if e.out.parents[1].name in
              ("minkunet", "salsanext", "polarnet") and e.seeds == (0,)}
    base = next(e for e in made if e.out.parents[1].name == "base"
                and e.out.parent.name == "synthetic-poss40" and e.seeds == (0,))
    assert set(table4) == {"minkunet", "salsanext", "polarnet"}
    for model, exp in table4.items():
        assert exp.target == base.target  # the same simulated scans, paired by seed
        cfg = exp.train_config(Run(0, Cell.parse("al-vcd@10")))
        assert (cfg.model.name, cfg.model.width, cfg.data.voxel_size) == (model, 0.25, 0.2)
        assert (cfg.selection.budget, cfg.selection.per_round, cfg.num_epochs) == (10, 2, 50)
        assert exp.train_config(Run(0, Cell("target-only"))).num_epochs == 50
    salsanext = table4["salsanext"].train_config(Run(0, Cell("target-only"))).model
    assert (salsanext.range_rows, salsanext.range_cols, salsanext.fov_up) == (40, 1024, 7.0)
    polarnet = table4["polarnet"].train_config(Run(0, Cell("target-only"))).model
    assert (polarnet.polar_rho_cells, polarnet.polar_phi_cells, polarnet.polar_z_cells,
            polarnet.polar_rho_max) == (120, 180, 16, 15.0)


def test_a_lane_waits_while_another_makes_the_same_data(tmp_path, monkeypatch, capsys):
    from pcal.errors import BusyError

    calls = []

    def busy_twice(*args):
        calls.append(args)
        if len(calls) < 3:
            raise BusyError(tmp_path / "data", "in use by process 1; wait for it to finish")

    monkeypatch.setattr(label_efficiency, "make_task_data", busy_twice)
    monkeypatch.setattr(label_efficiency.time, "sleep", lambda s: None)
    label_efficiency.make_data_waiting(tmp_path / "data", "synthetic->poss40", None, 2)
    assert len(calls) == 3 and capsys.readouterr().out.count("waiting 30 s") == 2
