"""``make report``: the static page over every dataset run, checked as files and in a browser.

The browser test drives Debian's ``chromium`` through Playwright's ``executable_path``
(Playwright's own browser download cannot work here). ``make setup`` installs chromium with apt
when it runs as root; without chromium, and not root, the test is skipped with the reason.
"""

from __future__ import annotations

import os
import re
import shutil
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

from pipeline.runs.report import last_runs, write_report
from tests.conftest import run_cli
from tests.test_dataset_runs import FAST_MESH, RECIPE

BROKEN = '[source]\nsimulate = { scene = "gradient" }\n[steps]\nrun = ["ingest", "dept"]\n'


class References(HTMLParser):
    """Every ``src`` and ``href`` of a page."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.links: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = dict(attrs)
        if tag == "img" and values.get("src"):
            self.images.append(values["src"] or "")
        if tag == "a" and values.get("href"):
            self.links.append(values["href"] or "")
        if tag in ("script", "iframe"):
            raise AssertionError(f"a report page has a <{tag}>")
        if tag == "link" and values.get("rel") == "stylesheet":
            raise AssertionError("a report page loads a stylesheet")


def references(page: Path) -> References:
    parser = References()
    parser.feed(page.read_text())
    return parser


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    """A datasets folder of three: one run, one never run, one broken; and the report."""
    root = tmp_path_factory.mktemp("report")
    datasets, out = root / "datasets", root / "out"
    datasets.mkdir()
    (datasets / "tiny.toml").write_text(RECIPE)
    (datasets / "never.toml").write_text(RECIPE.replace('"tiny"', '"never"'))
    (datasets / "broken.toml").write_text(BROKEN)
    (datasets / "large").mkdir()
    (datasets / "large" / "huge.toml").write_text(
        '[source]\nsimulate = { size = "4096x4096", mosaic = 4 }\n' + FAST_MESH)
    assert run_cli("run", datasets / "tiny.toml", "--out", out / "tiny", "-q") == 0
    write_report(datasets, out)
    return out


def test_every_image_and_link_of_the_report_exists(report):
    pages = [report / "index.html", *sorted((report / "report").glob("*.html"))]
    assert {p.name for p in pages} == {"index.html", "tiny.html", "never.html", "broken.html",
                                       "huge.html"}
    images = 0
    for page in pages:
        refs = references(page)
        for target in refs.images + refs.links:
            url = urlparse(target)
            assert not url.scheme and not url.netloc, f"{page.name}: {target} leaves the report"
            assert (page.parent / unquote(url.path)).exists(), f"{page.name}: {target}"
        images += len(refs.images)
    assert images >= 3 + 5  # the index's thumbnails, tiny's full-size images


def test_the_index_shows_status_figures_and_times(report):
    text = (report / "index.html").read_text()
    rows = {m.group(1): m.group(0) for m in
            re.finditer(r"<tr><td><a href='report/([a-z]+)\.html'>.*?</tr>", text)}
    assert set(rows) == {"tiny", "never", "broken", "huge"}
    assert "up to date" in rows["tiny"] and "µm" in rows["tiny"]
    assert "geometric" in rows["tiny"] and "7 × 72 × 56</span>" in rows["tiny"]
    assert "not run" in rows["never"]
    assert "descriptor error" in rows["broken"] and "unknown step" in rows["broken"]
    assert "make dataset NAME=huge" in rows["huge"]
    summary = (report / "SUMMARY.md").read_text()
    assert "| [tiny](report/tiny.html) | geometric (numpy) | 7 × 72 × 56 uint16 |" in summary
    page = (report / "report" / "tiny.html").read_text()
    assert "columns.png" in page and "Depth method parameters" in page and "[depth]" in page


def test_a_changed_descriptor_shows_as_changed(report, tmp_path):
    datasets = tmp_path / "datasets"
    datasets.mkdir()
    out = tmp_path / "out"
    shutil.copytree(report / "tiny", out / "tiny")
    (datasets / "tiny.toml").write_text(RECIPE.replace("[mesh]\n", "[mesh]\nstep = 3\n"))
    write_report(datasets, out)
    assert "changed: mesh" in (out / "index.html").read_text()
    assert "would run: its inputs or parameters changed" in \
        (out / "report" / "tiny.html").read_text()


@pytest.mark.parametrize("own", ["index.html", "SUMMARY.md", "report/notes.txt"])
def test_a_folder_of_the_users_is_never_written_into(report, tmp_path, own):
    datasets = tmp_path / "datasets"
    datasets.mkdir()
    (datasets / "tiny.toml").write_text(RECIPE)
    out = tmp_path / "out"
    shutil.copytree(report / "tiny", out / "tiny")
    (out / own).parent.mkdir(parents=True, exist_ok=True)
    (out / own).write_text("the user's own file\n")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    assert run_cli("report", "--datasets", datasets, "--out", out) == 2
    assert (out / own).read_text() == "the user's own file\n"
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before


def test_a_report_replaces_its_own_earlier_report(report, tmp_path):
    datasets = tmp_path / "datasets"
    datasets.mkdir()
    (datasets / "tiny.toml").write_text(RECIPE)
    out = tmp_path / "out"
    shutil.copytree(report, out)
    write_report(datasets, out)
    assert "tiny" in (out / "index.html").read_text()


def test_last_runs_says_when_nothing_was_done(report, tmp_path):
    datasets = tmp_path / "datasets"
    datasets.mkdir()
    (datasets / "tiny.toml").write_text(RECIPE)
    assert "ran tiny (simulate, ingest" in last_runs(datasets, report)
    out = tmp_path / "out"
    shutil.copytree(report / "tiny", out / "tiny")
    assert run_cli("run", datasets / "tiny.toml", "--out", out / "tiny", "-q") == 0
    assert last_runs(datasets, out) == "datasets: nothing changed; no work done (1 datasets " \
                                       "up to date)"


def chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        if os.geteuid() != 0:
            pytest.skip(reason="chromium is not installed and we are not root to install it "
                               "(as root, `make setup` installs Debian's chromium)")
        pytest.fail("chromium is missing; run `make setup` as root (it installs it with apt)")
    return path


def test_the_report_loads_in_a_real_browser_without_errors(report):
    executable = chromium()
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright is not installed (make setup)")
    problems: list[str] = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable,
                                    args=["--no-sandbox", "--disable-gpu"])
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
                if m.type in ("error", "warning") else None)
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        page.on("requestfailed", lambda r: problems.append(f"failed: {r.url}"))
        page.on("request", lambda r: problems.append(f"network: {r.url}")
                if not r.url.startswith(("file:", "data:")) else None)
        pages = [report / "index.html", *sorted((report / "report").glob("*.html"))]
        for path in pages:
            page.goto(path.as_uri())
            page.wait_for_load_state("load")
            broken = page.evaluate("""() => [...document.images]
                .filter(i => !i.complete || i.naturalWidth === 0).map(i => i.src)""")
            problems += [f"{path.name}: image did not load: {src}" for src in broken]
        page.goto((report / "index.html").as_uri())
        page.click("text=tiny")
        page.wait_for_load_state("load")
        assert page.title().startswith("tiny")
        browser.close()
    assert not problems, "\n".join(problems)
