"""``make report``: one static page over every dataset run, and its Markdown twin.

Writes, under the runs' folder (``out/datasets``):

- ``index.html``: a table of every descriptor in ``datasets/`` (and ``datasets/large/``): the
  depth method, the stack's size, the time of each step as a bar, RMS and valid fraction where
  there is a ground truth, whether the run is up to date with its descriptor and source, and
  thumbnails of the depth, all-in-focus image and mesh preview;
- ``report/NAME.html``: one page per dataset with the full-size images, the Fig. 7 column plot,
  the step table, the method's parameters and the descriptor itself;
- ``report/thumbs/``: the thumbnails; ``SUMMARY.md``: the table in Markdown.

Plain HTML and CSS: no script, nothing fetched from anywhere. "Up to date" is decided as
``dfd run`` decides it (:func:`pipeline.runs.dataset.dry_run`): the same keys, so the sources
are hashed again.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pipeline.errors import InputError
from pipeline.runs.dataset import LOG, METRICS, dry_run, read_metrics
from pipeline.runs.descriptor import Descriptor, load_descriptor
from pipeline.runs.plan import EXPORT_DIR, STORE
from pipeline.store.atomic import write_atomic

LARGE = "large"  # datasets/large/*.toml: listed, but not in `make datasets`
PAGES = "report"
THUMBS = f"{PAGES}/thumbs"
IMAGES = (("depth", "depth.png", "depth"), ("aif", "aif.png", "all-in-focus"),
          ("surface", "surface.png", "mesh preview"))
PAGE_IMAGES = (("depth.png", "depth"), ("confidence.png", "confidence"),
               ("aif.png", "all-in-focus"), ("surface.png", "mesh preview"),
               ("columns.png", "mean true vs estimated depth per column (Fig. 7)"))
STEP_COLOURS = {"simulate": "#8d6e63", "ingest": "#78909c", "register": "#ab47bc",
                "depth": "#1e88e5", "eval": "#26a69a", "aif": "#fb8c00", "mesh": "#43a047",
                "export": "#9e9d24"}
THUMB_SIZE = (240, 180)


def descriptor_files(datasets: Path) -> list[tuple[Path, bool]]:
    """``(descriptor, in the default set)``: ``datasets/*.toml``, then ``datasets/large/``."""
    return [(p, True) for p in sorted(datasets.glob("*.toml"))] + \
           [(p, False) for p in sorted((datasets / LARGE).glob("*.toml"))]


@dataclass
class Entry:
    """One dataset as the report shows it."""

    stem: str
    descriptor: Path
    default_set: bool
    folder: Path
    desc: Descriptor | None = None
    error: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    pending: list[tuple[str, str]] = field(default_factory=list)  # (step, why it would run)

    @property
    def name(self) -> str:
        return self.desc.name if self.desc else self.metrics.get("name", self.stem)

    @property
    def status(self) -> tuple[str, str]:
        """``(css class, words)``."""
        last = self.metrics.get("last_run", {})
        if self.error:
            return "bad", f"descriptor error: {self.error}"
        if not self.metrics:
            return "none", "not run" + ("" if self.default_set else " (large: make dataset "
                                                                     f"NAME={self.stem})")
        if last.get("status") == "failed":
            return "bad", f"failed at {last.get('failed_step')}: {last.get('error', '')}"
        if self.pending:
            return "stale", "changed: " + ", ".join(s for s, _ in self.pending)
        return "ok", "up to date"


def collect(datasets: Path, out: Path) -> list[Entry]:
    entries = []
    for path, default_set in descriptor_files(datasets):
        entry = Entry(path.stem, path, default_set, out / path.stem)
        entry.metrics = read_metrics(entry.folder)
        try:
            entry.desc = load_descriptor(path)
            if entry.metrics:
                entry.pending = [(s, w) for s, w in dry_run(entry.desc, entry.folder)
                                 if w is not None]
        except InputError as e:
            entry.error = f"{e.where}: {e.message}"
        entries.append(entry)
    return entries


# --- formatting ---------------------------------------------------------------------------

def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def depth_figure(value: float | None, unit: str | None) -> str:
    """A depth error in a readable unit (µm for mm stacks)."""
    if value is None:
        return "–"
    if unit == "mm":
        return f"{value * 1000:.2f} µm" if abs(value) < 1 else f"{value:.4g} mm"
    if unit == "um":
        return f"{value:.3f} µm"
    return f"{value:.3g} {unit or ''}".strip()


def size_text(metrics: dict[str, Any]) -> str:
    size = metrics.get("size")
    if not size:
        return "–"
    n, h, w = size["frames"]
    return f"{n} × {w} × {h} {size['dtype']}{' RGB' if size.get('color') else ''}"


def size_cell(metrics: dict[str, Any]) -> str:
    """The size on two lines: frames × W × H, then the pixel type."""
    size = metrics.get("size")
    if not size:
        return "–"
    n, h, w = size["frames"]
    kind = f"{size['dtype']}{' RGB' if size.get('color') else ''}"
    return f"<span class='nowrap'>{n} × {w} × {h}</span><div class='small'>{esc(kind)}</div>"


def seconds_text(s: float) -> str:
    return f"{s:.1f} s" if s < 100 else f"{s / 60:.1f} min"


def step_times(metrics: dict[str, Any]) -> list[tuple[str, float, float]]:
    """``(step, seconds, peak MiB)`` as last computed, in run order."""
    steps = metrics.get("steps", {})
    order = metrics.get("steps_run", list(steps))
    return [(s, steps[s]["seconds"], steps[s]["peak_rss_mb"]) for s in order if s in steps]


def time_bar(metrics: dict[str, Any]) -> str:
    times = step_times(metrics)
    total = sum(t for _, t, _ in times)
    if not total:
        return "–"
    segments = "".join(
        f'<span style="width:{max(100 * t / total, 0.8):.2f}%;background:{STEP_COLOURS[s]}" '
        f'title="{esc(s)}: {t:.2f} s, peak {m:.0f} MiB"></span>' for s, t, m in times)
    legend = " · ".join(f'<i style="color:{STEP_COLOURS[s]}">■</i> {esc(s)} {t:.1f}'
                        for s, t, _ in times)
    return (f'<div class="bar">{segments}</div><div class="small"><b>{seconds_text(total)}'
            f'</b>: {legend}</div>')


def method_text(metrics: dict[str, Any]) -> str:
    if "method" not in metrics:
        return "–"
    text = f"{metrics['method']} <span class='small'>({esc(metrics.get('backend', ''))})</span>"
    if metrics.get("aif_method"):
        text += f"<div class='small'>aif: {esc(metrics['aif_method'])}</div>"
    return text


def eval_cells(metrics: dict[str, Any]) -> tuple[str, str]:
    figures = metrics.get("eval")
    if not figures:
        return "–", "–"
    rms = depth_figure(figures.get("rms"), figures.get("unit"))
    share = figures.get("rms_of_range")
    if share is not None:
        rms += f"<div class='small'>{100 * share:.2f} % of range</div>"
    return rms, f"{figures['valid_fraction']:.3f}"


def make_thumbs(entry: Entry, out: Path) -> dict[str, str]:
    """Small JPEGs of the depth map, AIF and mesh preview; ``{kind: path from out}``."""
    from PIL import Image

    made = {}
    for kind, file, _ in IMAGES:
        src = entry.folder / file
        if not src.is_file():
            continue
        rel = f"{THUMBS}/{entry.stem}-{kind}.jpg"
        dst = out / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        Image.MAX_IMAGE_PIXELS = None  # our own large-scan PNGs
        with Image.open(src) as im:
            im.draft("RGB", THUMB_SIZE)
            im = im.convert("RGB")
            im.thumbnail(THUMB_SIZE, Image.LANCZOS)
            im.save(dst, quality=85, optimize=True)
        made[kind] = rel
    return made


# --- pages --------------------------------------------------------------------------------

CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:24px;
color:#1d2330;background:#f6f7f9}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:28px 0 8px}
a{color:#1565c0;text-decoration:none}a:hover{text-decoration:underline}
.sub{color:#5a6475;margin-bottom:18px}.small{font-size:12px;color:#5a6475}
table{border-collapse:collapse;background:#fff;box-shadow:0 1px 3px #0002;border-radius:6px}
th,td{padding:8px 10px;border-bottom:1px solid #e6e8ec;text-align:left;vertical-align:top}
th{background:#eef1f5;font-weight:600;font-size:13px}
td.num{text-align:right;white-space:nowrap}.nowrap{white-space:nowrap}
td:first-child{min-width:240px;max-width:320px}
.bar{display:flex;width:170px;height:10px;border-radius:3px;overflow:hidden;
background:#e6e8ec;margin:3px 0}
.bar span{display:block;height:100%}
.thumb img{display:block;max-width:160px;max-height:120px;border-radius:3px;
background:#ddd}
.badge{display:inline-block;padding:2px 8px;border-radius:10px;font-size:12px;
font-weight:600;max-width:220px}
.ok{background:#e3f4e6;color:#1b5e20}.stale{background:#fff3cd;color:#7a5200}
.none{background:#eceff1;color:#455a64}.bad{background:#fde2e2;color:#9b1c1c}
.grid{display:flex;flex-wrap:wrap;gap:16px}
.grid figure{margin:0;background:#fff;padding:8px;border-radius:6px;box-shadow:0 1px 3px #0002;
max-width:calc(50% - 24px)}
.grid img{max-width:100%;display:block}
figcaption{font-size:12px;color:#5a6475;margin-top:4px}
pre{background:#fff;padding:10px;border-radius:6px;box-shadow:0 1px 3px #0002;overflow:auto;
font-size:12px;max-height:420px}
dl{display:grid;grid-template-columns:max-content auto;gap:4px 16px;background:#fff;
padding:12px 16px;border-radius:6px;box-shadow:0 1px 3px #0002}dt{color:#5a6475}dd{margin:0}
"""


HTML_MARK = "<meta name='generator' content='dfd report'>"
MD_MARK = "by `make report`; the page is"
REPORT_MARK = ".dfd-report"  # in report/: the folder of pages and thumbnails is ours


def page(title: str, body: str) -> str:
    return ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
            f"{HTML_MARK}<meta name='viewport' content='width=device-width,initial-scale=1'>"
            f"<link rel='icon' href='data:,'><title>{esc(title)}</title>"
            f"<style>{CSS}</style></head><body>\n{body}\n</body></html>\n")


def index_row(entry: Entry, thumbs: dict[str, str]) -> str:
    css, words = entry.status
    m = entry.metrics
    rms, valid = eval_cells(m)
    cells = "".join(
        "<td class='thumb'>"
        + (f"<a href='{PAGES}/{esc(entry.stem)}.html'><img src='{esc(thumbs[k])}' "
           f"alt='{esc(entry.name)}: {label}'></a>" if k in thumbs else "–") + "</td>"
        for k, _, label in IMAGES)
    description = entry.desc.description if entry.desc else ""
    return (f"<tr><td><a href='{PAGES}/{esc(entry.stem)}.html'><b>{esc(entry.name)}</b></a>"
            f"<div class='small'>{esc(description)}</div></td>"
            f"<td>{method_text(m)}</td><td>{size_cell(m)}</td><td>{time_bar(m)}</td>"
            f"<td class='num'>{rms}</td><td class='num'>{valid}</td>"
            f"<td><span class='badge {css}'>{esc(words)}</span></td>{cells}</tr>")


def index_page(entries: list[Entry], thumbs: dict[str, dict[str, str]], generated: str) -> str:
    ok = sum(e.status[0] == "ok" for e in entries)
    total = sum(t for e in entries for _, t, _ in step_times(e.metrics))
    rows = "\n".join(index_row(e, thumbs[e.stem]) for e in entries)
    body = (f"<h1>Dataset runs</h1><div class='sub'>{len(entries)} datasets · {ok} up to date · "
            f"{seconds_text(total)} of compute in the latest results · generated {generated} "
            "by <code>make report</code></div>"
            "<table><thead><tr><th>dataset</th><th>depth method</th><th>frames × W × H</th>"
            "<th>time per step</th><th>RMS</th><th>valid</th><th>status</th><th>depth</th>"
            "<th>all-in-focus</th><th>mesh</th></tr></thead><tbody>\n"
            f"{rows}\n</tbody></table>"
            "<p class='small'>RMS is Eq. 39 over the pixels with an estimate; valid is the share "
            "of ground-truth pixels that got one. Times are those of the run that last computed "
            "each step. Datasets in <code>datasets/large/</code> are not part of "
            "<code>make datasets</code>.</p>")
    return page("dfd dataset runs", body)


def _facts(entry: Entry) -> str:
    m = entry.metrics
    desc = entry.desc
    rows = [("status", f"<span class='badge {entry.status[0]}'>{esc(entry.status[1])}</span>"),
            ("descriptor", f"<code>{esc(entry.descriptor)}</code>")]
    if desc is not None:
        source = (f"<code>{esc(desc.dump)}</code>" if desc.dump else
                  "<code>dfd simulate " + esc(" ".join(
                      f"{k}={v}" for k, v in (desc.recipe or {}).items())) + "</code>")
        rows += [("source", source), ("steps", esc(" → ".join(desc.steps)))]
    rows += [("frames × W × H", esc(size_text(m))), ("sweep", esc(m.get("sweep", "–"))),
             ("depth unit", esc(m.get("depth_unit", "–"))), ("depth method", method_text(m))]
    figures = m.get("eval")
    if figures:
        unit = figures.get("unit")
        rows += [("RMS (Eq. 39)", eval_cells(m)[0]),
                 ("MAE", depth_figure(figures.get("mae"), unit)),
                 ("bias", depth_figure(figures.get("bias"), unit)),
                 ("valid fraction", f"{figures['valid_fraction']:.4f}"),
                 ("true depth range", depth_figure(figures.get("truth_range"), unit))]
    for key in [k for k in m if k.startswith("eval_")]:
        f = m[key]
        rows.append((f"{key[5:]} RMS / valid", f"{f.get('rms')} {esc(f.get('unit', ''))} / "
                                               f"{f['valid_fraction']:.3f}"))
    last = m.get("last_run", {})
    if last:
        rows.append(("last run", esc(f"{last.get('started', '')}: ran "
                                     f"{', '.join(last.get('ran', [])) or 'nothing'}")))
    return "<dl>" + "".join(f"<dt>{k}</dt><dd>{v}</dd>" for k, v in rows) + "</dl>"


def _steps_table(entry: Entry) -> str:
    steps = entry.metrics.get("steps", {})
    pending = dict(entry.pending)
    rows = []
    for name, seconds, peak in step_times(entry.metrics):
        now = pending.get(name)
        rows.append(f"<tr><td><i style='color:{STEP_COLOURS[name]}'>■</i> {esc(name)}</td>"
                    f"<td class='num'>{seconds:.2f} s</td><td class='num'>{peak:.0f} MiB</td>"
                    f"<td>{esc(steps[name].get('computed', ''))}</td>"
                    f"<td>{'up to date' if now is None else esc('would run: ' + now)}</td></tr>")
    if not rows:
        return "<p>No step has run yet.</p>"
    return ("<table><thead><tr><th>step</th><th>time</th><th>peak RSS</th><th>computed</th>"
            "<th>now</th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>")


def dataset_page(entry: Entry) -> str:
    up = f"../{entry.stem}"
    figures = "".join(
        f"<figure><a href='{esc(up)}/{f}'><img src='{esc(up)}/{f}' alt='{esc(label)}'></a>"
        f"<figcaption>{esc(label)}</figcaption></figure>"
        for f, label in PAGE_IMAGES if (entry.folder / f).is_file())
    files = [f for f in ("surface.ply", METRICS, LOG) if (entry.folder / f).is_file()]
    files += sorted(f"{EXPORT_DIR}/{p.name}" for p in (entry.folder / EXPORT_DIR).glob("*"))
    links = " · ".join(f"<a href='{esc(up)}/{esc(f)}'>{esc(f)}</a>" for f in files)
    if (entry.folder / STORE).is_dir():
        links += f" · <code>{esc(entry.folder / STORE)}</code>"
    parameters = entry.metrics.get("parameters")
    desc = entry.desc
    body = (f"<p class='small'><a href='../index.html'>← all datasets</a></p>"
            f"<h1>{esc(entry.name)}</h1><div class='sub'>"
            f"{esc(desc.description if desc else '')}</div>{_facts(entry)}"
            + (f"<h2>Images</h2><div class='grid'>{figures}</div>" if figures else "")
            + f"<h2>Steps</h2>{_steps_table(entry)}"
            + (f"<h2>Files</h2><p>{links}</p>" if links else "")
            + (f"<h2>Depth method parameters</h2><pre>{esc(json.dumps(parameters, indent=2))}"
               "</pre>" if parameters else "")
            + (f"<h2>Descriptor</h2><pre>{esc(desc.text)}</pre>" if desc else ""))
    return page(f"{entry.name}: dfd dataset run", body)


def summary_markdown(entries: list[Entry], thumbs: dict[str, dict[str, str]],
                     generated: str) -> str:
    lines = [f"# Dataset runs\n\nGenerated {generated} by `make report`; the page is "
             "[index.html](index.html).\n",
             "| dataset | depth method | frames × W × H | time per step (s) | total | RMS | "
             "valid | status | depth | AIF | mesh |",
             "| --- | --- | --- | --- | ---: | ---: | ---: | --- | --- | --- | --- |"]
    for e in entries:
        m = e.metrics
        times = step_times(m)
        steps = ", ".join(f"{s} {t:.1f}" for s, t, _ in times) or "–"
        total = f"{sum(t for _, t, _ in times):.1f}" if times else "–"
        figures = m.get("eval") or {}
        rms = depth_figure(figures.get("rms"), figures.get("unit")) if figures else "–"
        valid = f"{figures['valid_fraction']:.3f}" if figures else "–"
        method = f"{m['method']} ({m.get('backend')})" if "method" in m else "–"
        pics = " | ".join(f"![{k}]({thumbs[e.stem][k]})" if k in thumbs[e.stem]
                          else "–" for k, _, _ in IMAGES)
        status = e.status[1].replace("|", "/")
        lines.append(f"| [{e.name}]({PAGES}/{e.stem}.html) | {method} | {size_text(m)} | "
                     f"{steps} | {total} | {rms} | {valid} | {status} | {pics} |")
    return "\n".join(lines) + "\n"


def write_report(datasets: Path, out: Path) -> Path:
    """Write the report of the runs under ``out`` for the descriptors in ``datasets``."""
    check_report_folder(out)
    entries = collect(datasets, out)
    generated = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    (out / PAGES).mkdir(parents=True, exist_ok=True)
    (out / PAGES / REPORT_MARK).touch()
    thumbs = {e.stem: make_thumbs(e, out) for e in entries}
    for e in entries:
        write_atomic(out / PAGES / f"{e.stem}.html", dataset_page(e))
    write_atomic(out / "SUMMARY.md", summary_markdown(entries, thumbs, generated))
    index = out / "index.html"
    write_atomic(index, index_page(entries, thumbs, generated))
    return index


def check_report_folder(out: Path) -> None:
    """Refuse, before writing anything, an ``out`` whose ``index.html``, ``SUMMARY.md`` or
    ``report/`` exist and are not an earlier report's (the user's own files are never
    replaced)."""
    def ours(path: Path, mark: str) -> bool:
        try:
            return path.is_file() and mark in path.read_text(encoding="utf-8",
                                                             errors="replace")[:4096]
        except OSError:
            return False

    for path, mark in ((out / "index.html", HTML_MARK), (out / "SUMMARY.md", MD_MARK)):
        if (path.exists() or path.is_symlink()) and not ours(path, mark):
            raise InputError("--out", f"{path} exists and was not written by dfd report; "
                                      "nothing was written")
    pages = out / PAGES
    if (pages.exists() or pages.is_symlink()) and not (
            pages.is_dir() and not pages.is_symlink() and (pages / REPORT_MARK).is_file()):
        raise InputError("--out", f"{pages} exists and was not written by dfd report; "
                                  "nothing was written")


def last_runs(datasets: Path, out: Path, default_set_only: bool = True) -> str:
    """One line on what the latest ``dfd run`` of each dataset did (for ``make datasets``)."""
    did, idle, missing = [], [], []
    for path, default_set in descriptor_files(datasets):
        if default_set_only and not default_set:
            continue
        last = read_metrics(out / path.stem).get("last_run")
        if not last:
            missing.append(path.stem)
        elif last.get("ran"):
            did.append(f"{path.stem} ({', '.join(last['ran'])})")
        else:
            idle.append(path.stem)
    if not did and not missing:
        return f"datasets: nothing changed; no work done ({len(idle)} datasets up to date)"
    parts = [f"ran {'; '.join(did)}"] if did else []
    parts += [f"{len(idle)} up to date"] if idle else []
    parts += [f"never run: {', '.join(missing)}"] if missing else []
    return "datasets: " + ", ".join(parts)
