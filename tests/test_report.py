"""``workbench report``: the paper's values beside the workbench's, rendered as HTML and Markdown.

The fast tests build a report from a hand-made study folder (a runs.csv whose cells are chosen
so that each agreement label comes out once, by the rule of ``paper.compare``, checked here by
hand) and check the page with html.parser: every cell labelled as the rule says, every
in-page link has its target, every image is inlined. The slow tests run a real quick report
and open it in headless Chromium.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from types import SimpleNamespace

import pytest

from studies.cli import main
from studies.report import GENERATED_MARK, ReportSettings, write_report
from studies.report.build import StudyData
from studies.sweep import SweepSpec
from test_hostile import tree_digest
from test_output_safety import assert_refused

#: runs.csv columns the comparison reads.
COLUMNS = ("controller", "robots", "beta", "seed", "attack", "IAE", "status")


class Page(HTMLParser):
    """ids, in-page links, other links and image sources of an HTML page, and the agreement
    class of the last cell of every row of each table (by table id)."""

    def __init__(self):
        super().__init__()
        self.ids, self.anchors, self.links, self.images = [], [], [], []
        self.rows, self._table, self._last = {}, None, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if "id" in a:
            self.ids.append(a["id"])
        if tag == "a" and "href" in a:
            (self.anchors if a["href"].startswith("#") else self.links).append(a["href"])
        if tag in ("img", "script", "link", "iframe") and ("src" in a or "href" in a):
            self.images.append((tag, a.get("src", a.get("href"))))
        if tag == "table":
            self._table = a.get("id", "")
            self.rows.setdefault(self._table, [])
        if tag == "td":
            self._last = a.get("class", "")
        if tag == "tr":
            self._last = None

    def handle_endtag(self, tag):
        if tag == "tr" and self._table is not None and self._last is not None:
            self.rows[self._table].append(self._last.split()[0] if self._last else "")
        if tag == "table":
            self._table = None


def parse(text: str) -> Page:
    page = Page()
    page.feed(text)
    page.close()
    return page


def check_links(text: str) -> Page:
    """No broken in-page link, no duplicate id, nothing loaded from outside the page."""
    page = parse(text)
    assert len(page.ids) == len(set(page.ids)), "duplicate ids"
    missing = [h for h in page.anchors if h[1:] not in page.ids]
    assert not missing, f"links without a target: {missing}"
    assert not page.links, f"links out of the page: {page.links}"
    for tag, src in page.images:
        assert tag == "img" and src.startswith("data:image/png;base64,"), (tag, src[:60])
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    return page


def _png(path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(2, 1.5))
    ax.plot([0, 1], [0, 1])
    fig.savefig(path)
    plt.close(fig)


def fake_study(root: Path) -> StudyData:
    """The affine study's folder, made by hand: three seeds per cell of the paper's affine
    experiment table (dslc / drhrl x beta 0.5, 1 on 4 robots, learned attack).

    Paper values 4.41, 4.06, 6.54, 6.31 (affine_experiment.csv).  With t_{0.975,2} = 4.303:
    dslc 0.5: 4.0, 4.4, 4.8 -> mean 4.4, h = 4.303 * 0.4 / sqrt 3 = 0.99 >= 0.01: within CI;
    dslc 1: 5.99, 6.0, 6.01 -> h = 0.025 < 1.94, median 6.0 / 4.06 = 1.48 <= 2: within factor;
    drhrl 0.5: 19.5, 20, 20.5 -> 20 / 6.54 = 3.06: outside; drhrl 1: two of three diverged
    -> median inf: diverged.  The linear-attack rows must be left out (select attack =
    learned): they hold the paper's values exactly and would change every label."""
    rows = []
    cells = {("dslc", "0.5"): (4.0, 4.4, 4.8), ("dslc", "1"): (5.99, 6.0, 6.01),
             ("drhrl", "0.5"): (19.5, 20.0, 20.5), ("drhrl", "1"): (float("inf"), float("inf"), 3.0)}
    paper = {("dslc", "0.5"): 4.41, ("dslc", "1"): 4.06, ("drhrl", "0.5"): 6.54, ("drhrl", "1"): 6.31}
    for (ctrl, beta), values in cells.items():
        for seed, v in enumerate(values):
            status = "diverged" if v == float("inf") else "ok"
            rows.append((ctrl, 4, beta, seed, "learned", "inf" if status == "diverged" else repr(v), status))
            rows.append((ctrl, 4, beta, seed, "linear", repr(paper[(ctrl, beta)]), "ok"))
    root.mkdir(parents=True)
    (root / "runs.csv").write_text(",".join(COLUMNS) + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))
    _png(root / "figures" / "IAE_vs_beta.png")
    findings = (SimpleNamespace(claim="dslc beats drhrl at beta 0.5", holds=True, evidence="4.4 against 20",
                                where="M = 4"),
                SimpleNamespace(claim="drhrl never diverges", holds=False, evidence="2 of 3 diverged at beta 1",
                                where=""))
    study = SimpleNamespace(name="affine", summary="hand-made affine folder", help="the affine test study",
                            kind="paper", order=0, paper=("affine_experiment",), findings=lambda result: findings)
    spec = SweepSpec(controllers=("dslc", "drhrl"), robots=(4,), betas=(0.5, 1.0), seeds=3, attacks=("learned",))
    return StudyData(study=study, root=root, specs={"": spec}, result=SimpleNamespace(name="affine"))


@pytest.fixture
def written(tmp_path):
    out = tmp_path / "rep"
    data = fake_study(out / "studies" / "affine")
    settings = ReportSettings(out=str(out), findings=str(tmp_path / "findings.md"))
    compared, findings = write_report([data], settings, "abc123", [], out)
    return out, compared, findings


def test_cells_are_labelled_by_the_rule(written):
    out, compared, _ = written
    (table, frame, absent), = compared
    assert absent == ()
    assert table.name == "affine_experiment"
    assert list(frame.agreement) == ["within_ci", "within_factor", "outside", "diverged"]
    assert list(frame.n) == [3, 3, 3, 3]   # the linear rows are not counted
    page = check_links((out / "index.html").read_text())
    assert page.rows["paper-affine-experiment"] == ["agree-ci", "agree-factor", "disagree", "diverged"]
    summary = page.rows["agreement-summary"]
    assert len(summary) == 2   # the table's row and the total
    text = (out / "index.html").read_text()
    assert "6 ± 0.025" in text and "4.4 ± 0.99" in text   # mean ± h as derived in fake_study


def test_page_is_self_contained_and_links_resolve(written):
    out, _, _ = written
    html_text = (out / "index.html").read_text()
    page = check_links(html_text)
    assert len(page.images) == 1
    src = page.images[0][1]
    assert base64.b64decode(src.split(",", 1)[1]) == (out / "studies/affine/figures/IAE_vs_beta.png").read_bytes()
    for anchor in ("agreement", "study-affine", "study-affine-affine-experiment"):
        assert anchor in page.ids


def test_markdown_links_and_anchors(written):
    out, _, _ = written
    md = (out / "report.md").read_text()
    targets = set(re.findall(r'<a id="([^"]+)"></a>', md))
    for link in re.findall(r"\]\(([^)]+)\)", md):
        if link.startswith("#"):
            assert link[1:] in targets, link
        else:
            assert (out / link).is_file(), link
    assert "✔ within CI" in md and "≈ within factor 2 (x1.48)" in md and "✘ not (x3.06)" in md
    assert "∞ diverged (2 of 3)" in md


def test_findings_are_printed_holding_or_not(written, tmp_path):
    out, _, findings = written
    assert [f["holds"] for f in findings["affine"]] == [True, False]
    page = (out / "index.html").read_text()
    assert '<li class="holds"><strong>dslc beats drhrl at beta 0.5</strong> (M = 4): holds.' in page
    assert '<li class="fails"><strong>drhrl never diverges</strong>: does not hold.' in page
    generated = (tmp_path / "findings.md").read_text().splitlines()
    assert generated[0] == GENERATED_MARK
    assert "Generated by `workbench report`" in generated[2] and "abc123" in generated[2]
    assert not any(line.startswith("![") for line in generated)   # figures named, not linked


# ---------------------------------------------------------------------------- bad input
refused = assert_refused   # exit 2, one line naming the field, nothing under the folder changed


def test_system_folder_refused(capsys, tmp_path):
    refused(["report", "--quick", "--out", "/tmp"], "--out", tmp_path, capsys)
    refused(["report", "--quick", "--out", "/usr/share/report"], "--out", tmp_path, capsys)


def test_unknown_study_refused_and_nothing_written(capsys, tmp_path):
    line = refused(["report", "--quick", "--only", "affine,afine2", "--out", tmp_path / "r"], "--only", tmp_path,
                   capsys)
    assert "afine2" in line and "affine" in line
    assert not (tmp_path / "r").exists()
    refused(["report", "--quick", "--only", "affine,affine", "--out", tmp_path / "r"], "--only", tmp_path, capsys)
    refused(["report", "--quick", "--workers", "0", "--out", tmp_path / "r"], "--workers", tmp_path, capsys)


def test_foreign_folder_refused(capsys, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    refused(["report", "--quick", "--only", "affine", "--out", out], "--out", tmp_path, capsys)


def test_damaged_study_folder_refused_on_resume(capsys, tmp_path):
    out = tmp_path / "r"
    (out / "studies" / "affine").mkdir(parents=True)
    (out / "report.json").write_text(json.dumps({"command": "report"}))
    (out / "studies" / "affine" / "sweep.json").write_text("{not json")
    line = refused(["report", "--quick", "--only", "affine", "--resume", "--out", out], "--out", tmp_path, capsys)
    assert "sweep.json" in line
    # another sweep's record in a study's folder: refused too, not overwritten
    (out / "studies" / "affine" / "sweep.json").write_text(json.dumps({"fingerprint": "x", "spec": {}}))
    refused(["report", "--quick", "--only", "affine", "--resume", "--out", out], "--out", tmp_path, capsys)


def test_findings_file_not_ours_refused(capsys, tmp_path):
    (tmp_path / "findings.md").write_text("# hand-written\n")
    refused(["report", "--quick", "--only", "affine", "--out", tmp_path / "r", "--findings", tmp_path / "findings.md"],
            "--findings", tmp_path, capsys)
    refused(["report", "--quick", "--only", "affine", "--out", tmp_path / "r", "--findings",
             tmp_path / "r" / "report.md"], "--findings", tmp_path, capsys)


# ---------------------------------------------------------------------------- a real report
def _chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("chromium is not installed (CI=true): apt-get install -y chromium")
        pytest.skip("chromium is not installed: apt-get install -y chromium (CONTRIBUTING.md, 'The report')")
    return found


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    """A real quick report of one study (dslc on 6 robots, two per-robot beta vectors, 10 s)."""
    out = tmp_path_factory.mktemp("report") / "r"
    code = main(["report", "--quick", "--only", "heterogeneous-beta", "--workers", "1", "--quiet",
                 "--no-certificates", "--out", str(out)])
    assert code == 0
    return out


@pytest.mark.slow
def test_quick_report_writes_both_files(quick_report):
    page = check_links((quick_report / "index.html").read_text())
    assert page.images, "no figure inlined"
    assert page.rows["paper-heterogeneous-beta"]   # the paper table beside the runs
    md = (quick_report / "report.md").read_text()
    for link in re.findall(r"\]\(([^)#][^)]*)\)", md):
        assert (quick_report / link).is_file(), link
    record = json.loads((quick_report / "report.json").read_text())
    assert record["command"] == "report" and record["finished"]
    times = record["times"]   # wall and CPU seconds of each step
    assert set(times) == {"heterogeneous-beta", "writing"} and times["heterogeneous-beta"]["state"] == "ran"
    assert all(t["wall_seconds"] >= 0 and t["cpu_seconds"] >= 0 for t in times.values())
    # run again: the finished study is not run again (its folder untouched), the page is
    # rewritten the same (but for the report's own commit, should HEAD have moved meanwhile)
    def page_text():
        return re.sub(r"[0-9a-f]{40}(-dirty)?", "COMMIT", (quick_report / "index.html").read_text())

    before, studies = page_text(), tree_digest(quick_report / "studies")
    assert main(["report", "--quick", "--only", "heterogeneous-beta", "--workers", "1", "--quiet",
                 "--no-certificates", "--out", str(quick_report)]) == 0
    assert tree_digest(quick_report / "studies") == studies
    assert page_text() == before


@pytest.mark.slow
def test_killed_report_resumes(quick_report, tmp_path, capsys):
    """A copy of the report as a kill during its study's sweep leaves it (one cell record gone,
    no runs.csv, manifest, tables, figures or study.json; report.json unfinished): without
    --resume it is refused in one line, nothing written; with --resume only the missing cell
    is run, to the same IAE (same seed, same machine: bit-identical), the kept cell's record
    is untouched, and report.json records the study's time as resumed."""
    out = tmp_path / "r"
    shutil.copytree(quick_report, out)
    study = out / "studies" / "heterogeneous-beta"
    kept, lost = sorted((study / "cells").glob("*.json"))
    kept_bytes, lost_record = kept.read_bytes(), json.loads(lost.read_text())
    for name in ("manifest.json", "runs.csv", "study.json"):
        (study / name).unlink()
    for path in study.glob("table_*"):
        path.unlink()
    shutil.rmtree(study / "figures")
    lost.unlink()
    marker = json.loads((out / "report.json").read_text())
    (out / "report.json").write_text(json.dumps({**marker, "finished": None}))
    args = ["report", "--quick", "--only", "heterogeneous-beta", "--workers", "1", "--quiet", "--no-certificates",
            "--out", str(out)]
    line = refused(args, "--out", out, capsys)
    assert "--resume" in line
    assert main(args + ["--resume"]) == 0
    assert kept.read_bytes() == kept_bytes
    again = json.loads(lost.read_text())
    assert again["IAE"] == lost_record["IAE"] and again["status"] == lost_record["status"]
    record = json.loads((out / "report.json").read_text())
    assert record["finished"] and record["times"]["heterogeneous-beta"]["state"] == "resumed"
    assert record["times"]["heterogeneous-beta"]["cpu_seconds"] > 0
    assert (out / "index.html").is_file() and (study / "runs.csv").is_file()


#: Appended to a copy of index.html: after the load event, every image decoded and every
#: table laid out with a non-zero box, the result written into the page for --dump-dom.
CHECK_SCRIPT = """<script>
window.addEventListener('load', () => {
  const imgs = [...document.images];
  const broken = imgs.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt);
  const tables = [...document.querySelectorAll('table')];
  const hidden = tables.filter(t => { const r = t.getBoundingClientRect(); const s = getComputedStyle(t);
    return !(r.width > 0 && r.height > 0 && s.visibility !== 'hidden' && s.display !== 'none'); }).length;
  const pre = document.createElement('pre'); pre.id = 'check-result';
  pre.textContent = JSON.stringify({images: imgs.length, broken: broken, tables: tables.length, hidden: hidden});
  document.body.appendChild(pre);
});
</script>"""


@pytest.mark.slow
def test_page_in_headless_chromium(quick_report, tmp_path):
    exe = _chromium()
    page = (quick_report / "index.html").read_text()
    probe = tmp_path / "probe.html"
    probe.write_text(page.replace("</body>", CHECK_SCRIPT + "</body>"))
    flags = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=15000"]
    res = subprocess.run(flags + ["--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=180)
    found = re.search(r'<pre id="check-result">([^<]*)</pre>', res.stdout)
    assert found, res.stderr[-2000:]
    result = json.loads(found.group(1).replace("&quot;", '"'))
    assert result["images"] == len(parse(page).images) > 0
    assert result["broken"] == [] and result["tables"] > 0 and result["hidden"] == 0, result
    shot = tmp_path / "shot.png"
    subprocess.run(flags + ["--hide-scrollbars", "--window-size=1280,2400", f"--screenshot={shot}",
                            (quick_report / "index.html").as_uri()], capture_output=True, timeout=180)
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[:2] == (2400, 1280) and pixels.std() > 0.05   # not a blank page


# ---------------------------------------------------------------------------- generated sections' findings
def test_drmpc_speed_finding_per_cell():
    """Per (study, attack, M, beta): the median over runs of compute_ms_median / M against 5 ms.
    M = 2: runs 6 and 12 ms -> median 9 ms / 2 = 4.5 ms (holds); M = 4: 24 ms / 4 = 6 ms (not)."""
    import pandas as pd

    from studies.report import build

    runs = pd.DataFrame({"study": "s", "attack": "linear", "robots": [2, 2, 4], "beta": "1",
                         "compute_ms_median": [6.0, 12.0, 24.0]})
    out = build.drmpc_speed_findings(runs)
    assert [(h, e, w) for _, h, e, w in out] == [(True, "s, linear, M = 2, beta = 1: 4.5 ms", "1 of 2 cells"),
                                               (False, "s, linear, M = 4, beta = 1: 6 ms", "1 of 2 cells")]
    assert all("wall time" in claim for claim, *_ in out)


def test_certificate_findings_need_a_stable_sampled_loop():
    """A row counts as certified when feasible, rechecked and its mean-square radius < 1; the
    paper preset's claim holds when exactly beta = 0 is certified."""
    import pandas as pd

    from studies.report import build

    frame = pd.DataFrame({"beta": [0.0, 0.5, 1.0], "feasible": ["True", "True", "False"],
                          "inequality_holds": ["True", "True", "True"], "mean_square_radius": [0.96, 1.39, 1.0]})
    every, only_zero = build.certificate_findings(frame, "lmi_paper_M20")
    assert every[1] is False and every[2] == "certified at beta = 0 of 3 values"   # radius 1.39: not certified
    assert only_zero[1] is True and only_zero[3] == "lmi_paper_M20"
    (every,) = build.certificate_findings(frame.assign(mean_square_radius=0.9, feasible="True"), "lmi_consistent_M2")
    assert every[1] is True
    assert build.certificate_findings(frame.drop(columns="feasible"), "lmi_paper_M2") == []
