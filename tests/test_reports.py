"""Tests of the robustness report (``python -m reports``).

Tables are compared with golden text made from the committed fixture runs under
``tests/fixtures/reports/`` (a real 2-frame bevcar.robustness run and a hand-made closed-loop
suite in the episodes.jsonl schema). Regenerate the golden files after an intended change with
``REPORTS_UPDATE_GOLDEN=1 pytest tests/test_reports.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from metrics.stats import poisson_rate_ci, rank_correlation
from reports import ReportError
from reports.__main__ import main
from reports.bev import BLUE, GREEN, RED, error_map
from reports.build import build_report
from reports.figures import driving_vs_iou, iou_vs_severity
from reports.format import to_csv, to_latex, to_markdown
from reports.html import table_html
from reports.loaders import add_model_mce, detect_kind, load_inputs, load_robustness, load_suite
from reports.qualitative import qualitative_panels
from reports.tables import (
    closed_loop_groups,
    closed_loop_table,
    conditions_table,
    correlation_table,
    iou_table,
    rings_table,
    robustness_table,
)

FIX = Path(__file__).parent / "fixtures" / "reports"
ROB = FIX / "robustness"
SUITE = FIX / "suite"
SUITE_SIM = FIX / "suite_sim"
GOLDEN = FIX / "golden"
#: Headless browser names, looked up on PATH in this order (as a user's shell would find them).
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")
#: CI sets this to 1 (.ci/run): there a missing browser fails the screenshot test instead of skipping it.
REQUIRE_BROWSER = os.environ.get("BEVCAR_REQUIRE_BROWSER") == "1"
UPDATE = os.environ.get("REPORTS_UPDATE_GOLDEN") == "1"


@pytest.fixture(scope="module")
def inputs():
    return load_inputs([ROB, SUITE])


def _tables(inputs):
    runs, suites = inputs.robustness, inputs.suites
    return {
        "iou": iou_table(runs),
        "robustness": robustness_table(runs),
        "rings": rings_table(runs),
        "conditions": conditions_table(runs),
        "closed_loop": closed_loop_table(suites),
        "correlation": correlation_table(suites),
    }


@pytest.mark.parametrize("fmt", ["md", "csv", "tex"])
def test_tables_match_golden(inputs, fmt):
    render = {"md": to_markdown, "csv": to_csv, "tex": to_latex}[fmt]
    for name, table in _tables(inputs).items():
        path = GOLDEN / f"{name}.{fmt}"
        text = render(table)
        if UPDATE:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
        assert path.is_file(), f"missing golden file {path.name}; run with REPORTS_UPDATE_GOLDEN=1"
        assert text == path.read_text(encoding="utf-8"), (
            f"{name}.{fmt} differs from its golden file"
        )


def test_summary_only_run_gives_same_tables(tmp_path):
    """A run with only summary.json reads the same numbers as one rebuilt from its records."""
    shutil.copy(ROB / "summary.json", tmp_path / "summary.json")
    from_summary = load_robustness(tmp_path)
    from_records = load_robustness(ROB)
    assert (from_summary.source, from_records.source) == ("summary", "records")
    assert to_markdown(iou_table([from_summary])) == to_markdown(iou_table([from_records]))
    assert to_markdown(robustness_table([from_summary])) == to_markdown(
        robustness_table([from_records])
    )
    assert from_records.robustness["tiny"]["vehicle_iou"]["mCE"] == pytest.approx(99.9625, abs=1e-3)


def test_mce_against_a_model_of_the_run(tmp_path):
    shutil.copy(ROB / "summary.json", tmp_path / "summary.json")
    run = load_robustness(tmp_path)
    for block in run.robustness.values():
        for b in block.values():
            b.pop("mCE", None)
    assert add_model_mce(run, "tiny-camera-only") and not add_model_mce(run, "nope")
    # the fixture summary's mCE was made the same way (tiny against tiny-camera-only)
    assert run.robustness["tiny"]["vehicle_iou"]["mCE"] == pytest.approx(99.9625, abs=1e-3)
    assert "mCE" not in run.robustness["tiny-camera-only"]["vehicle_iou"]


def test_two_runs_with_the_same_model_are_labelled_by_dir(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(ROB, a)
    shutil.copytree(ROB, b)
    models = [r["model"] for r in iou_table(load_inputs([a, b]).robustness).rows]
    assert "a/tiny" in models and "b/tiny-camera-only" in models


def test_detect_kind_and_one_line_errors(tmp_path, capsys):
    assert detect_kind(ROB) == "robustness" and detect_kind(SUITE) == "suite"
    with pytest.raises(ReportError, match="episodes.jsonl"):
        detect_kind(tmp_path)
    (tmp_path / "run.json").write_text("{}")
    with pytest.raises(ReportError, match="records"):
        detect_kind(tmp_path)
    with pytest.raises(ReportError, match="no such directory"):
        detect_kind(tmp_path / "nope")
    suite_dir = tmp_path / "suite"
    suite_dir.mkdir()
    (suite_dir / "summary.json").write_text("[]")
    with pytest.raises(ReportError, match="episodes.jsonl is missing"):
        load_inputs([suite_dir])
    assert main(["build", str(tmp_path), "--out", str(tmp_path / "rep")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m reports: error: ") and "\n" not in err and "records" in err


def test_suite_reader_accepts_nested_fields_and_torn_lines(tmp_path):
    eps = [
        {
            "scenario": "highway",
            "seed": s,
            "perception": "camera-only",
            "corruption": "night",
            "severity": 2,
            "status": "ok",
            "metrics": {
                "driving_score": 50.0 + s,
                "collisions": 0,
                "km_driven": 1.0,
                "phantom_braking": [1.0, 2.0],
            },
            "iou": {"global": 30.0 + s, "ring": 20.0, "corridor": 10.0},
        }
        for s in range(3)
    ]
    text = "\n".join(json.dumps(e) for e in eps) + '\n{"scenario": "hig'
    (tmp_path / "episodes.jsonl").write_text(text)
    suite = load_suite(tmp_path)
    assert len(suite.episodes) == 3
    assert len(suite.warnings) == 1 and "episodes.jsonl: torn last line" in suite.warnings[0]
    e = suite.episodes[2]
    assert e.condition == "night@2" and e.values["driving_score"] == 52.0
    assert (
        e.values["iou_global"] == 32.0
        and e.values["phantom_braking"] == 2.0
        and e.values["km"] == 1.0
    )
    row = closed_loop_table([suite]).rows[0]
    assert row["phantom_per_km"] == pytest.approx(2.0) and row["coll_hi"] == pytest.approx(
        1229.7, abs=0.1
    )
    (tmp_path / "episodes.jsonl").write_text('{"scenario": "x"}\n')
    with pytest.raises(ReportError, match="lacks perception, status"):
        load_suite(tmp_path)


def test_sim_suite_output_is_read_and_shared_oracle_counted_once(tmp_path):
    """episodes.jsonl as bevcar.suite writes it; two suites repeat the same oracle episodes."""
    for name in ("a", "b"):
        shutil.copytree(SUITE_SIM, tmp_path / name)
    suites = load_inputs([tmp_path / "a", tmp_path / "b"]).suites
    groups = closed_loop_groups(suites)
    assert sorted(groups) == [("oracle (gt)", "clean"), ("surrogate:camera-only", "night@3")]
    assert [len(v) for v in groups.values()] == [2, 2]
    e = groups[("surrogate:camera-only", "night@3")][0]
    assert e.values["km"] > 0 and e.values["iou_ring"] is not None and e.values["success"] == 0
    assert [r["n"] for r in correlation_table(suites).rows][:1] == [2]  # oracle rows left out


def test_poisson_interval_is_exact_garwood():
    rate, lo, hi = poisson_rate_ci(0, 2.0, per=1000.0)
    assert rate == 0.0 and lo == 0.0 and hi == pytest.approx(3.6889 / 2 * 1000, rel=1e-4)
    rate, lo, hi = poisson_rate_ci(1, 1.0)
    assert (rate, lo, hi) == pytest.approx((1.0, 0.02532, 5.5716), rel=1e-3)
    assert poisson_rate_ci(3, 0.0) == (None, None, None)


def test_rank_correlation_is_deterministic_and_defined():
    x = [1, 2, 3, 4, 5, 6, 7, 8]
    y = [2, 1, 4, 3, 6, 5, 8, 7]
    a, b = rank_correlation(x, y, "spearman"), rank_correlation(x, y, "spearman")
    assert a == b and a.rho == pytest.approx(0.9048, abs=1e-4) and a.low <= a.rho <= a.high
    k = rank_correlation(x, y, "kendall")
    assert k.rho == pytest.approx(0.7143, abs=1e-4) and k.low is not None
    assert rank_correlation([1, 1, 1], [1, 2, 3]).rho is None
    assert rank_correlation([1, 2], [1, 2]).rho is None


def _non_blank(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 1000
    px = np.asarray(Image.open(path).convert("RGB"), dtype=np.float32)
    assert px.std() > 5.0, f"{path.name} looks blank"


def test_figures_are_written_and_non_empty(inputs, tmp_path):
    _non_blank(iou_vs_severity(inputs.robustness, tmp_path / "sev.png"))
    _non_blank(driving_vs_iou(inputs.suites, tmp_path / "drv.png"))


def test_error_map_colours():
    gt = np.array([[1, 1, 0, 0]], bool)
    base = np.array([[0, 1, 1, 0]], bool)
    pred = np.array([[1, 0, 1, 0]], bool)
    img = error_map(pred, base, gt, np.ones_like(gt))
    assert tuple(img[0, 0]) == pytest.approx(GREEN)  # baseline missed, model right
    assert tuple(img[0, 1]) == pytest.approx(BLUE)  # model missed, baseline right
    assert tuple(img[0, 2]) == pytest.approx(RED)  # both wrong
    assert tuple(img[0, 3]) == pytest.approx((1.0, 1.0, 1.0))


def test_qualitative_panels_skip_with_a_note_without_a_model_pair(tmp_path):
    run = load_robustness(ROB)
    run.results = {"tiny": run.results["tiny"]}
    path, note = qualitative_panels(run, tmp_path / "q.png")
    assert path is None and "skipped" in note and "compare two" in note


def test_html_table_keeps_cell_text(inputs):
    html = table_html(robustness_table(inputs.robustness))
    assert '<td class="num">103.3</td>' in html and "<th>mRR</th>" in html


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    build_report([ROB, SUITE], out, qualitative=False, episode=False)
    return out


def test_report_layout_and_self_contained_html(report):
    html = (report / "index.html").read_text()
    md = (report / "index.md").read_text()
    for name in ("iou", "robustness", "rings", "conditions", "closed_loop", "correlation"):
        for ext in ("md", "csv", "tex"):
            assert (report / "tables" / f"{name}.{ext}").is_file()
    assert html.count("data:image/png;base64,") == 2 and "<table>" in html
    assert 'src="http' not in html and "file://" not in html and str(FIX) not in html
    for link in ("figures/iou_vs_severity.png", "figures/driving_vs_iou.png", "tables/iou.csv"):
        assert link in md and (report / link).is_file()
    assert str(FIX.parent) not in md


def find_browser() -> str | None:
    """The first of BROWSERS on PATH, or None."""
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def test_html_renders_in_headless_chromium(report, tmp_path):
    browser = find_browser()
    if browser is None:
        msg = f"no headless browser on PATH (looked for {', '.join(BROWSERS)}); install chromium"
        if REQUIRE_BROWSER:
            pytest.fail(msg + " (BEVCAR_REQUIRE_BROWSER=1: CI must run this test)")
        pytest.skip(msg)
    shot = tmp_path / "shot.png"
    cmd = [
        browser,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        f"--screenshot={shot}",
        "--window-size=1200,900",
        (report / "index.html").resolve().as_uri(),
    ]
    subprocess.run(cmd, check=False, capture_output=True, timeout=60)
    _non_blank(shot)
    px = np.asarray(Image.open(shot).convert("L"))
    assert px.shape == (900, 1200) and (px < 128).mean() > 0.01  # some dark text on the page


def test_a_suite_without_snapshots_gets_a_note_not_a_demo_episode(inputs, tmp_path):
    from reports.build import _episode_section

    sec = _episode_section(inputs, tmp_path)
    assert not sec.figures and "no episode snapshots" in sec.notes[0]


def test_reports_import_neither_torch_nor_a_job():
    """torch and timm take seconds to import: only the qualitative panels (imported when asked
    for) may pull them in. No job module is imported either (the layer rule of .importlinter)."""
    code = (
        "import sys, reports.build, reports.__main__, reports.demo, reports.episode, "
        "reports.loaders, reports.bev; "
        "bad = [m for m in ('torch', 'timm', 'reports.qualitative', 'bevcar.robustness', "
        "'bevcar.train', 'bevcar.suite') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def _tear_last_line(path: Path) -> None:
    """What a kill between a record's JSON and its newline leaves: complete JSON, no newline."""
    data = path.read_bytes()
    assert data.endswith(b"\n")
    path.write_bytes(data[:-1])


def test_torn_record_line_is_not_counted_and_is_warned_about(tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(ROB, run)
    (run / "summary.json").unlink()  # results come from the records alone
    last = json.loads((run / "records.jsonl").read_text().splitlines()[-1])
    _tear_last_line(run / "records.jsonl")
    loaded = load_robustness(run)
    assert len(loaded.warnings) == 1 and str(run / "records.jsonl") in loaded.warnings[0]
    assert loaded.results[last["model"]][last["run"]]["n_frames"] == 1  # the torn frame is out
    assert not loaded.complete
    out = tmp_path / "rep"
    assert main(["build", str(run), "--out", str(out), "--no-qualitative", "--no-episode"]) == 0
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "warning" in ln]
    assert len(warnings) == 1 and str(run / "records.jsonl") in warnings[0]
    assert "torn last line" in (out / "index.md").read_text()


def test_damaged_record_line_is_one_error_line(tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(ROB, run)
    lines = (run / "records.jsonl").read_text().splitlines(keepends=True)
    lines[1] = '{"model": "tiny", "run": \n'  # complete line, not JSON: damage, not a kill
    (run / "records.jsonl").write_text("".join(lines))
    assert main(["build", str(run), "--out", str(tmp_path / "rep"), "--no-qualitative"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{run / 'records.jsonl'}:2" in err


# --- sweep (per-cell) tables and figure ---------------------------------------------------------


def _sweep_rows():
    from metrics.driving import aggregate

    rows = []
    for cell, iou, coll in (("oracle", 100.0, 0), ("good", 85.0, 0), ("mid", 50.0, 1), ("poor", 20.0, 3)):
        eps = [
            {"status": "ok", "perception": "oracle" if cell == "oracle" else "surrogate", "driving_score": 100.0 - (100 - iou) / 2 + k,
             "route_completion": 100.0, "success": int(k > 0), "collision": int(k < coll), "collision_at_fault": int(k < coll),
             "phantom_events": 0, "missed_events": coll, "distance_km": 0.6, "iou_vehicle": iou + k, "iou_corridor": iou,
             "iou_vehicle_i": int(iou), "iou_vehicle_u": 100}
            for k in range(4)
        ]
        rows.append({"cell": cell, "perception": eps[0]["perception"], **aggregate(eps)})
    return rows


def test_dose_response_and_cell_correlation_tables_name_their_aggregation(tmp_path):
    from metrics.driving import cell_correlations
    from reports.figures import driving_vs_iou_cells
    from reports.tables import cell_correlation_table, dose_response_table

    rows = _sweep_rows()
    md = to_markdown(dose_response_table(rows))
    assert "per-episode means" in md and "dataset-level" in md and "Poisson" in md and "metrics.iou" in md
    poor = next(line for line in md.splitlines() if line.startswith("| poor"))
    # 3 collisions over 2.4 km = 1250 / 1000 km with its exact interval
    lo, hi = poisson_rate_ci(3, 2.4, per=1000.0)[1:]
    assert f"1250 [{lo:.0f}, {hi:.0f}]" in poor
    corr = cell_correlations(rows, ("iou_vehicle",), ("driving_score", "collisions_per_1000km"))
    cmd = to_markdown(cell_correlation_table(corr))
    assert "oracle is left out" in cmd
    ds = next(c for c in corr if c["driving"] == "driving_score")
    assert ds["cells"] == 3 and ds["spearman"] == pytest.approx(1.0)
    png = driving_vs_iou_cells(rows, tmp_path / "f.png")
    assert png is not None and Image.open(png).size[0] > 400
    assert driving_vs_iou_cells(rows[:2], tmp_path / "none.png") is None  # one measured cell: nothing to fit


def _captured(monkeypatch):
    """Keep the figures the drawing functions save (the test reads their artists)."""
    import reports.figures as figures

    figs: list = []
    real_save = figures.save_figure

    def keep(fig, path):
        figs.append(fig)
        fig.canvas.draw()  # lay out before _save closes it
        return real_save(fig, path)

    monkeypatch.setattr(figures, "save_figure", keep)
    return figs


def test_figures_come_as_png_pdf_svg_and_the_same_inputs_give_the_same_bytes(inputs, tmp_path):
    for name in ("a", "b"):
        iou_vs_severity(inputs.robustness, tmp_path / name / "sev.png")
    for ext in ("png", "pdf", "svg"):
        a, b = (tmp_path / n / f"sev.{ext}" for n in ("a", "b"))
        assert a.stat().st_size > 1000 and a.read_bytes() == b.read_bytes(), ext
    assert (tmp_path / "a" / "sev.pdf").read_bytes().startswith(b"%PDF")


def test_a_model_keeps_its_colour_and_the_driving_axes_hold_the_data(inputs, tmp_path, monkeypatch):
    from matplotlib.colors import to_hex

    from reports.figures import DS_RANGE, MIN_FIT_POINTS, palette

    figs = _captured(monkeypatch)
    colours = palette(["zeta", "alpha", "mid"])
    assert colours == palette(["mid", "zeta", "alpha", "mid"])  # order of appearance does not matter
    assert len(set(colours.values())) == 3
    # an open-loop model and its closed-loop row group share their colour
    both = palette(["tiny", "network (tiny)", "oracle (gt)"])
    assert both["tiny"] == both["network (tiny)"] != both["oracle (gt)"]
    driving_vs_iou(inputs.suites, tmp_path / "drv.png")
    fig = figs[-1]
    ax = fig.axes[0]
    assert ax.get_legend() is None and fig.legends, "the legend sits below the panels, off the data"
    assert ax.get_ylim()[0] == DS_RANGE[0] and ax.get_ylim()[1] >= DS_RANGE[1]
    xs = np.concatenate([c.get_offsets()[:, 0] for c in ax.collections])
    for line in ax.get_lines():  # the least-squares line, only when there are enough episodes
        assert len(xs) >= MIN_FIT_POINTS
        lx, ly = line.get_data()
        assert min(lx) >= xs.min() - 1e-9 and max(lx) <= xs.max() + 1e-9
        assert min(ly) >= DS_RANGE[0] and max(ly) <= DS_RANGE[1]
    # each row group is drawn in its palette colour
    groups = [t.get_text() for t in fig.legends[0].get_texts() if not t.get_text().startswith("least")]
    pal = palette(groups)
    for coll in ax.collections:
        assert to_hex(coll.get_facecolor()[0]) == to_hex(pal[coll.get_label()])


def test_mce_against_a_model_of_the_run_has_a_paired_interval(tmp_path):
    """From records, the mRR and the --mce-baseline mCE get scene-bootstrap intervals: the
    fixture's two frames as two scenes, the scenes drawn once for both models."""
    lines = (ROB / "records.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    for r in recs:
        r["scene"] = f"scene-{r['frame_index']}"
    (tmp_path / "records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    shutil.copy(ROB / "run.json", tmp_path / "run.json")
    run = load_robustness(tmp_path)
    assert add_model_mce(run, "tiny-camera-only")
    b = run.robustness["tiny"]["map_miou"]
    assert b["mCE_ci"][0] <= b["mCE"] <= b["mCE_ci"][1]
    assert b["mRR_ci"][0] <= b["mRR"] <= b["mRR_ci"][1]
    row = next(r for r in robustness_table([run]).rows if r["model"] == "tiny" and r["metric"] == "map mIoU")
    assert row["mCE_ci"] == f"[{b['mCE_ci'][0]:.1f}, {b['mCE_ci'][1]:.1f}]"
