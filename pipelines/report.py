"""A self-contained comparison page of one MLflow experiment: sweeps, ablations, trials.

    u2rle report --experiment debug --out runs/report
    u2rle report --experiment paper --tracking-uri http://tracking:5000 --out runs/report-paper

:func:`build_report` reads every run of the experiment (run layout: :mod:`pipelines.tracking`)
and writes into ``DIR``:

- ``report.md``: the document in Markdown (tables in the paper's format, figures linked
  as the PNG files beside it);
- ``report.html``: the same document, its Markdown rendered by markdown-it-py into the
  Jinja2 template ``pipelines/templates/report.html.j2`` (inline CSS), every figure embedded
  as a base64 data URI. No script, no network: the page opens offline and can be mailed
  around without an MLflow server;
- the PNG figures (``curves_*.png``, ``heatmap_*.png``, ``params_*.png``, ``scatter_*.png``,
  ``ablation_*.png``).

The page has one section per parent run (``u2rle.role`` = ``sweep`` or ``ablation``,
newest first), then one for trial runs outside any sweep (``u2rle trial`` debug runs).
A section holds: a summary (trials finished / failed, best trial, its merge policy,
objective and test metrics); the trials in the paper's table format (mean depth error per
ground-truth depth bin 1..10 m and 2D IoU %, best objective first, the paper's ``zind_main``
rows beside them, from the tables shipped in ``u2rle/data/paper_tables.json`` or
``$U2RLE_PAPER_TABLES``) with a scalar table
and the failed trials apart; the best trial's initial / refinement / merged rows (validation,
and test when the sweep scored it) beside ``ablation_two_stage_zind``; error-vs-depth curves;
the best trial's merge-policy heatmap; the sampled hyper-parameters against the objective
(parallel coordinates and a scatter grid); for ablations the ``report/report.md`` and
``report/ablation.png`` artifacts; and the run ids, to look runs up in the MLflow UI.
Missing or NaN values are shown as "–".
"""

from __future__ import annotations

import base64
import html
import logging
import math
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import numpy as np

from u2rle.merge import PolicySearchResult
from u2rle.metrics import N_DEPTH_BINS
from u2rle.objectives import OBJECTIVES
from u2rle.plots import plot_depth_error, plot_policy_heatmap
from u2rle.tables import PAPER_TABLES_ENV, load_paper_tables, paper_table

__all__ = ["build_report", "markdown_to_html", "render_page", "plot_parallel_coordinates", "plot_param_scatter"]

log = logging.getLogger(__name__)

PARENT_ROLES = ("sweep", "ablation")
MAX_CURVES = 12  # error-vs-depth lines per figure (the best trials); more make an unreadable legend
LOG_AXIS_RATIO = 100.0  # a positive parameter spanning this factor or more gets a log axis
MISSING = "–"  # shown for a missing or NaN value
FIG_DPI = 120
SCALAR_COLUMNS = (  # (metric key without prefix, header, scale, digits)
    ("depth_err_mean", "depth err (m)", 1.0, 4),
    ("far_depth_err", "far depth err (m)", 1.0, 4),
    ("iou2d", "2D IoU (%)", 100.0, 2),
    ("iou3d", "3D IoU (%)", 100.0, 2),
    ("area_err_m2", "area err (m²)", 1.0, 3),
)

TEMPLATE = "report.html.j2"  # in pipelines/templates: the page around the rendered Markdown


# --------------------------------------------------------------------------------------
# Runs
# --------------------------------------------------------------------------------------
@dataclass
class _Run:
    """One MLflow run, as the page needs it (``metrics``: the latest value of each)."""

    run_id: str
    name: str
    status: str  # MLflow's: FINISHED, FAILED, RUNNING, KILLED, SCHEDULED
    start_time: int | None  # ms since the epoch
    tags: dict[str, str]
    params: dict[str, str]
    metrics: dict[str, float]
    children: list[_Run] = field(default_factory=list)

    @property
    def role(self) -> str:
        return self.tags.get("u2rle.role", "")

    @property
    def parent_id(self) -> str | None:
        return self.tags.get("mlflow.parentRunId")

    @property
    def trial_id(self) -> str:
        return self.tags.get("u2rle.trial_id") or self.name or self.run_id[:8]

    @property
    def state(self) -> str:
        """``finished`` (with final validation metrics), ``failed``, ``stopped early``, or MLflow's status."""
        if self.status == "FAILED" or self.tags.get("u2rle.status") == "failed":
            return "failed"
        if self.status == "FINISHED":
            return "finished" if any(k.startswith("val/") for k in self.metrics) else "stopped early"
        return self.status.lower()

    @property
    def label(self) -> str:
        """The row name: the trial id, with an ablation trial's variant and seed."""
        extra = [self.tags[k] if k == "u2rle.variant" else f"seed {self.tags[k]}"
                 for k in ("u2rle.variant", "u2rle.seed") if k in self.tags]
        return _cell(self.trial_id + (f" ({', '.join(extra)})" if extra else ""))

    @property
    def objective(self) -> float:
        return _float(self.metrics.get("objective"))

    @property
    def error(self) -> str:
        """The last line of the error tag (the exception), shortened."""
        text = self.tags.get("u2rle.error") or self.tags.get("u2rle.config_error") or ""
        lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
        if not lines:
            return "no error recorded"
        return _shorten(lines[-1], 200)

    def stage(self, prefix: str) -> dict[str, float]:
        """Metrics under ``prefix`` (``val/``, ``val_initial/``, ``test/``...) without it."""
        return {k[len(prefix):]: v for k, v in self.metrics.items() if k.startswith(prefix)}

    def sampled(self) -> dict[str, str]:
        return {k[len("sampled."):]: v for k, v in self.params.items() if k.startswith("sampled.")}


def _float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _num(v: Any, digits: int = 4, scale: float = 1.0) -> str:
    f = _float(v)
    return f"{scale * f:.{digits}f}" if math.isfinite(f) else MISSING


def _cell(s: Any) -> str:
    """Text safe inside a Markdown table cell (no pipes, no newlines, no backticks)."""
    return " ".join(str(s).replace("|", "/").replace("`", "'").split())


def _shorten(s: str, n: int) -> str:
    return s if len(s) <= n else s[: n - 1] + "…"


def _when(ms: int | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(ms / 1000)) if ms else MISSING


def _dashes(table: str) -> str:
    """``u2rle.tables`` writes a missing cell as "-"; the page writes "–" everywhere."""
    return re.sub(r"(?<=\| )-(?= \|)", MISSING, table)


def _safe_uri(uri: str) -> str:
    """The tracking URI without a password, for printing."""
    parts = urlsplit(uri)
    if parts.password is None:
        return uri
    host = parts.hostname or ""
    netloc = f"{parts.username}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit(parts._replace(netloc=netloc))


def _client(tracking_uri: str):
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    # downloads of a few small artifacts should not print progress bars into the CLI's output
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    from mlflow.tracking import MlflowClient

    if tracking_uri.startswith("sqlite:///"):
        db = Path(tracking_uri[len("sqlite:///"):])
        if not db.is_file():  # MlflowClient would quietly create an empty database there
            raise ValueError(f"no MLflow database at {db} (tracking URI {tracking_uri})")
    from pipelines.tracking import prepare_sqlite_store

    prepare_sqlite_store(tracking_uri)  # an older schema is upgraded once, under the store's lock
    return MlflowClient(tracking_uri=tracking_uri)


def _experiment(client, name: str, tracking_uri: str):
    exp = client.get_experiment_by_name(name)
    if exp is None:
        names = sorted(e.name for e in client.search_experiments())
        raise ValueError(f"no MLflow experiment named {name!r} at {_safe_uri(tracking_uri)}; existing "
                         f"experiments: {', '.join(repr(n) for n in names) if names else '(none)'}")
    return exp


def _load_runs(client, experiment_id: str) -> list[_Run]:
    runs, token = [], None
    while True:
        page = client.search_runs([experiment_id], max_results=1000, order_by=["attributes.start_time DESC"],
                                  page_token=token)
        for r in page:
            runs.append(_Run(r.info.run_id, r.info.run_name or "", r.info.status, r.info.start_time,
                             dict(r.data.tags), dict(r.data.params), dict(r.data.metrics)))
        token = page.token
        if not token:
            return runs


def _group(runs: list[_Run]) -> tuple[list[_Run], list[_Run]]:
    """(parent runs newest first, each with its children; runs outside any parent)."""
    by_id = {r.run_id: r for r in runs}
    referenced = {r.parent_id for r in runs if r.parent_id in by_id}
    parents = [r for r in runs if r.role in PARENT_ROLES or r.run_id in referenced]
    parent_ids = {p.run_id for p in parents}
    for r in runs:
        if r.parent_id in parent_ids and r.run_id not in parent_ids:
            by_id[r.parent_id].children.append(r)
    orphans = [r for r in runs if r.run_id not in parent_ids and r.parent_id not in parent_ids]
    key = lambda r: -(r.start_time or 0)  # noqa: E731
    return sorted(parents, key=key), sorted(orphans, key=key)


def _fetch(client, run_id: str, path: str, dst: Path) -> Path | None:
    """Download one artifact of a run to ``dst``; ``None`` when the run has no such file."""
    folder = path.rsplit("/", 1)[0] if "/" in path else None
    try:
        if not any(f.path == path and not f.is_dir for f in client.list_artifacts(run_id, folder)):
            return None
        dst.mkdir(parents=True, exist_ok=True)
        return Path(client.download_artifacts(run_id, path, str(dst)))
    except Exception as exc:  # noqa: BLE001 - an unreadable artifact leaves a note, not a crash
        log.warning("run %s: could not download %s: %s", run_id, path, exc)
        return None


# --------------------------------------------------------------------------------------
# Hyper-parameter figures
# --------------------------------------------------------------------------------------
@dataclass
class _Axis:
    """A sampled parameter (or the objective) on a common axis.

    ``values``: ``(N,)`` the number each trial plots at (a category's index for
    categorical values, ``nan`` where missing); ``norm``: ``(N,)`` the same mapped to
    [0, 1] (min-max, on log10 for a log axis); ``ticks``: ``(norm position, real label)``.
    """

    name: str
    values: np.ndarray
    norm: np.ndarray
    ticks: list[tuple[float, str]]
    log: bool = False
    categories: list[str] | None = None


def _parse(v: Any) -> float | str | None:
    if v is None:
        return None
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    s = str(v).strip()
    if s.lower() in ("true", "false", "none", ""):
        return s
    try:
        return float(s)
    except ValueError:
        return s


def _make_axis(name: str, raw: list[Any], n_ticks: int = 5) -> _Axis:
    parsed = [_parse(v) for v in raw]
    present = [p for p in parsed if p is not None]
    if present and all(isinstance(p, float) for p in present):
        vals = np.array([math.nan if p is None else p for p in parsed], dtype=np.float64)
        finite = vals[np.isfinite(vals)]
        lo, hi = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 0.0)
        log_axis = lo > 0 and hi / lo >= LOG_AXIS_RATIO
        fwd = np.log10 if log_axis else (lambda x: x)
        if hi == lo:
            return _Axis(name, vals, np.where(np.isfinite(vals), 0.5, np.nan), [(0.5, f"{lo:.4g}")], log_axis)
        tlo, thi = fwd(lo), fwd(hi)
        norm = (fwd(vals) - tlo) / (thi - tlo)
        # enough significant digits that neighbouring tick labels differ
        span = abs(hi - lo) / max(abs(hi), abs(lo), 1e-300)
        digits = max(3, int(math.ceil(-math.log10(span))) + 2) if span > 0 else 3
        ticks = []
        for t in np.linspace(0.0, 1.0, n_ticks):
            real = tlo + t * (thi - tlo)
            ticks.append((float(t), f"{10 ** real if log_axis else real:.{digits}g}"))
        return _Axis(name, vals, norm, ticks, log_axis)
    # categorical: numbers first in numeric order, then strings alphabetically
    cats = sorted({str(p) if not isinstance(p, float) else p for p in present},
                  key=lambda c: (0, c, "") if isinstance(c, float) else (1, 0.0, c))
    labels = [f"{c:.4g}" if isinstance(c, float) else c for c in cats]
    index = {c: i for i, c in enumerate(cats)}
    key = lambda p: p if isinstance(p, float) else str(p)  # noqa: E731
    vals = np.array([math.nan if p is None else index[key(p)] for p in parsed], dtype=np.float64)
    span = max(len(cats) - 1, 1)
    norm = vals / span if len(cats) > 1 else np.where(np.isfinite(vals), 0.5, np.nan)
    ticks = [((i / span) if len(cats) > 1 else 0.5, _shorten(lab, 14)) for i, lab in enumerate(labels)]
    return _Axis(name, vals, norm, ticks, categories=labels)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _objective_cmap(higher_is_better: bool) -> str:
    return "viridis" if higher_is_better else "viridis_r"  # the best trials bright, as in the heatmap


def plot_parallel_coordinates(
    params: dict[str, list[Any]],
    objective: list[float],
    path: str | Path,
    objective_name: str = "objective",
    higher_is_better: bool = False,
    best: int | None = None,
) -> Path:
    """Parallel coordinates: one vertical axis per parameter and one for the objective.

    Args:
        params: ``{name: [value per trial]}``, numbers or categories (strings, mapped to
            their index); ``None`` where a trial lacks the parameter.
        objective: ``(N,)`` the objective of each trial; lines are coloured by it.
        best: index of the best trial, drawn on top with a black outline.

    Each axis is min-max normalised (log10 when a positive parameter spans
    :data:`LOG_AXIS_RATIO` or more) and labelled with its real range. Returns the path.
    """
    plt = _pyplot()
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    axes = [_make_axis(k, v) for k, v in params.items()]
    axes.append(_make_axis(objective_name, list(objective)))
    obj = np.asarray(objective, dtype=np.float64)
    finite = obj[np.isfinite(obj)]
    cnorm = Normalize(float(finite.min()), float(finite.max()) if finite.max() > finite.min()
                      else float(finite.min()) + 1e-12)
    cmap = plt.get_cmap(_objective_cmap(higher_is_better))
    x = np.arange(len(axes))
    fig, ax = plt.subplots(figsize=(max(6.4, 1.9 * len(axes)), 4.6))
    ys = np.stack([a.norm for a in axes], axis=1)  # (N, n_axes)
    order = np.argsort(cnorm(obj) if higher_is_better else -cnorm(obj))  # the best drawn last
    for i in order:
        if i == best:
            continue
        ax.plot(x, ys[i], color=cmap(cnorm(obj[i])), lw=1.6, alpha=0.85)
    if best is not None:
        ax.plot(x, ys[best], color="black", lw=4.0, zorder=3)
        ax.plot(x, ys[best], color=cmap(cnorm(obj[best])), lw=2.2, zorder=4, label="best trial")
        ax.legend(fontsize=8, loc="upper right", bbox_to_anchor=(1.0, 1.13))
    for j, a in enumerate(axes):
        ax.axvline(j, color="0.3", lw=0.9, zorder=1)
        for pos, lab in a.ticks:
            ax.plot([j - 0.02, j], [pos, pos], color="0.3", lw=0.9)
            ax.text(j - 0.04, pos, lab, ha="right", va="center", fontsize=7, color="0.15", zorder=5,
                    bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.75, "pad": 0.6})
    ax.set_xticks(x)
    ax.set_xticklabels([a.name + (" (log)" if a.log else "") for a in axes], fontsize=8, rotation=12)
    ax.set_xlim(-0.45, len(axes) - 0.8)
    ax.set_ylim(-0.05, 1.05)
    ax.set_yticks([])
    for side in ("left", "right", "top", "bottom"):
        ax.spines[side].set_visible(False)
    ax.set_title(f"sampled hyper-parameters vs {objective_name}", fontsize=10)
    fig.colorbar(ScalarMappable(norm=cnorm, cmap=cmap), ax=ax, pad=0.01,
                 label=f"{objective_name} ({'higher' if higher_is_better else 'lower'} is better)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=FIG_DPI)
    plt.close(fig)
    return path


def plot_param_scatter(
    params: dict[str, list[Any]],
    objective: list[float],
    path: str | Path,
    objective_name: str = "objective",
    higher_is_better: bool = False,
    best: int | None = None,
) -> Path:
    """A grid of scatter plots, the objective against each parameter (best trial starred).

    Same arguments as :func:`plot_parallel_coordinates`. Returns the path.
    """
    plt = _pyplot()
    axes = [_make_axis(k, v) for k, v in params.items()]
    obj = np.asarray(objective, dtype=np.float64)
    ncols = min(3, len(axes))
    nrows = math.ceil(len(axes) / ncols)
    fig, grid = plt.subplots(nrows, ncols, figsize=(4.0 * ncols, 3.2 * nrows), squeeze=False)
    for k, a in enumerate(axes):
        ax = grid[k // ncols][k % ncols]
        ax.scatter(a.values, obj, c=obj, cmap=_objective_cmap(higher_is_better), edgecolors="0.3", s=36)
        if best is not None:
            ax.plot(a.values[best], obj[best], marker="*", color="red", markersize=15, linestyle="none",
                    label="best")
            ax.legend(fontsize=7, loc="best")
        if a.categories is not None:
            ax.set_xticks(range(len(a.categories)))
            ax.set_xticklabels([_shorten(c, 14) for c in a.categories], fontsize=8)
            ax.set_xlim(-0.5, len(a.categories) - 0.5)
        elif a.log:
            ax.set_xscale("log")
        ax.margins(0.08)
        ax.set_xlabel(a.name, fontsize=9)
        ax.set_ylabel(objective_name, fontsize=9)
        ax.grid(alpha=0.3)
    for k in range(len(axes), nrows * ncols):
        grid[k // ncols][k % ncols].set_visible(False)
    fig.suptitle(f"{objective_name} ({'higher' if higher_is_better else 'lower'} is better) "
                 "against each sampled hyper-parameter", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=FIG_DPI)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------
# Markdown -> HTML (markdown-it-py, CommonMark with tables; raw HTML is escaped)
# --------------------------------------------------------------------------------------
SAFE_LINK = re.compile(r"^(https?://|#|[^:/?#]*(?:[/?#]|$))", re.I)  # web links, anchors, relative paths


def _slug(text: str) -> str:
    s = re.sub(r"[^\w\s-]", "", re.sub(r"`|\*\*", "", text).lower())
    return re.sub(r"[\s]+", "-", s.strip()) or "section"


def _data_uri(path: Path) -> str:
    mime = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}
    return f"data:{mime.get(path.suffix.lower(), 'application/octet-stream')};base64," + \
        base64.b64encode(path.read_bytes()).decode("ascii")


def _inline_tokens(children: list, image_dir: Path | None) -> list:
    """Inline tokens with unsafe links unwrapped and local images embedded (or noted as missing)."""
    from markdown_it.token import Token

    out, dropped = [], 0
    for tok in children:
        if tok.type == "link_open" and not SAFE_LINK.match(str(tok.attrGet("href") or "")):
            dropped += 1  # keep the label, drop the link (no javascript:, file: ... in a shared page)
            continue
        if tok.type == "link_close" and dropped:
            dropped -= 1
            continue
        if tok.type == "image":
            src = str(tok.attrGet("src") or "")
            path = image_dir / src if image_dir is not None and not re.match(r"^[a-z][\w+.-]*:|/", src, re.I) else None
            if path is None or not path.is_file():
                note = Token("html_inline", "", 0)
                note.content = f'<span class="note">[missing figure: {html.escape(tok.content)}]</span>'
                out.append(note)
                continue
            tok.attrSet("src", _data_uri(path))
        out.append(tok)
    return out


def _u2rle_rules(state: Any, image_dir: Path | None) -> None:
    """The page's conventions on the parsed tokens (a markdown-it core rule).

    Headings get unique ``id`` anchors (:func:`_slug`); right-aligned table columns get
    ``class="num"``, rows named "... (paper)" ``class="paper"``; quotes are notes; a
    paragraph that is one image becomes a ``<figure>`` captioned by its alt text.
    """
    from markdown_it.token import Token

    tokens = state.tokens
    used: set[str] = set()
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if tok.type == "heading_open":
            title = tokens[i + 1].content
            anchor, n = _slug(title), 2
            while anchor in used:
                anchor, n = f"{_slug(title)}-{n}", n + 1
            used.add(anchor)
            tok.attrSet("id", anchor)
        elif tok.type in ("th_open", "td_open") and "text-align:right" in str(tok.attrGet("style") or ""):
            del tok.attrs["style"]
            tok.attrSet("class", "num")
        elif tok.type == "tr_open":
            first = next((t for t in tokens[i + 1:] if t.type == "inline"), None)
            if first is not None and first.content.strip().endswith("(paper)"):
                tok.attrSet("class", "paper")
        elif tok.type == "blockquote_open":
            tok.attrSet("class", "note")
        elif tok.type == "inline" and tok.children is not None:
            tok.children = _inline_tokens(tok.children, image_dir)
            kids = [c for c in tok.children if not (c.type == "text" and not c.content.strip())]
            if (len(kids) == 1 and kids[0].type == "image" and i > 0 and tokens[i - 1].type == "paragraph_open"
                    and tokens[i + 1].type == "paragraph_close"):
                tokens[i - 1].tag = tokens[i + 1].tag = "figure"
                caption = Token("html_block", "", 0)
                caption.content = f"<figcaption>{html.escape(kids[0].content)}</figcaption>\n"
                tokens.insert(i + 1, caption)
        i += 1


def markdown_to_html(text: str, image_dir: Path | None = None) -> str:
    """Markdown (CommonMark and pipe tables, by markdown-it-py) as an HTML fragment.

    Raw HTML in the text is escaped. Headings get ``id`` anchors from :func:`_slug`;
    ``---:`` columns are right-aligned (``class="num"``); rows named "... (paper)" get
    ``class="paper"``; ``> `` quotes are notes; an image path relative to ``image_dir`` is
    embedded as a base64 data URI (any other image is noted as missing: the page never
    fetches anything); a paragraph that is one image becomes a ``<figure>`` with its alt
    text as caption; links other than web links, anchors and relative paths keep only
    their text.
    """
    from markdown_it import MarkdownIt

    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    md.validateLink = lambda url: True  # unsafe links are unwrapped by _u2rle_rules instead of left as text
    md.core.ruler.push("u2rle", lambda state: _u2rle_rules(state, image_dir))
    return md.render(text)


def render_page(experiment: str, body: str) -> str:
    """The whole page: the Jinja2 template ``pipelines/templates/report.html.j2`` around ``body``."""
    from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape

    env = Environment(loader=PackageLoader("pipelines", "templates"), autoescape=select_autoescape(["j2", "html"]),
                      undefined=StrictUndefined, keep_trailing_newline=True)
    return env.get_template(TEMPLATE).render(experiment=experiment, body=body)


def _demote(markdown: str, by: int) -> str:
    """Headings ``by`` levels deeper (at most ``######``), for embedding a report."""
    return re.sub(r"^(#{1,6})(?=\s)", lambda m: "#" * min(6, len(m.group(1)) + by), markdown, flags=re.M)


# --------------------------------------------------------------------------------------
# The sections
# --------------------------------------------------------------------------------------
@dataclass
class _Context:
    client: Any
    out: Path
    tmp: Path
    paper: dict[str, dict[str, Any]] | None
    tracking_uri: str
    experiment_id: str


def _direction(parent: _Run | None, trials: list[_Run]) -> tuple[str, bool]:
    """(objective metric name, higher is better): the direction from the objective registry."""
    name = (parent.params.get("search.objective") if parent is not None else None) or next(
        (t.params["merge.objective"] for t in trials if "merge.objective" in t.params), "depth_err_mean")
    return name, OBJECTIVES[name].higher_is_better if name in OBJECTIVES else False


def _ranked(trials: list[_Run], higher_is_better: bool) -> list[_Run]:
    """Finished trials, best objective first (those without one last)."""
    done = [t for t in trials if t.state == "finished"]
    sign = -1.0 if higher_is_better else 1.0
    return sorted(done, key=lambda t: (not math.isfinite(t.objective),
                                       sign * t.objective if math.isfinite(t.objective) else 0.0))


def _best(parent: _Run | None, ranked: list[_Run]) -> tuple[_Run | None, str]:
    """The best trial (the parent's ``u2rle.best_trial_id``, else the top ranked) and a note."""
    tag = parent.tags.get("u2rle.best_trial_id") if parent is not None else None
    if tag:
        for t in (parent.children if parent is not None else []):
            if t.trial_id == tag:
                return t, ""
        note = f"the parent names best trial `{_cell(tag)}`, which is not among its child runs"
        return (ranked[0] if ranked else None), note
    return (ranked[0] if ranked else None), ""


def _run_link(ctx: _Context, run: _Run) -> str:
    rid = f"`{run.run_id}`"
    if ctx.tracking_uri.startswith(("http://", "https://")):
        base = _safe_uri(ctx.tracking_uri).rstrip("/")
        if "***" not in base:
            return f"[{rid}]({base}/#/experiments/{ctx.experiment_id}/runs/{run.run_id})"
    return rid


def _scalar_table(trials: list[_Run], best: _Run | None, sampled_keys: list[str]) -> str:
    head = ["Trial", "objective", *[h for _, h, _, _ in SCALAR_COLUMNS], "U (m)", "distance (m)",
            *sampled_keys]
    numeric = len(head) - len(sampled_keys) - 1  # sampled values may be categories: left-aligned
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * numeric + "---|" * len(sampled_keys)]
    for t in trials:
        val = t.stage("val/")
        cells = [t.label + (" **(best)**" if t is best else ""), _num(t.objective)]
        cells += [_num(val.get(k), d, scale) for k, _, scale, d in SCALAR_COLUMNS]
        cells += [_num(t.metrics.get(f"merge/{k}"), 3) for k in ("u_threshold", "distance_threshold")]
        sampled = t.sampled()
        cells += [_cell(_shorten(sampled[k], 24)) if k in sampled else MISSING for k in sampled_keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _policy_text(parent: _Run | None, best: _Run | None) -> str:
    p = parent.params if parent is not None else {}
    u = p.get("best.merge.u_threshold", best.metrics.get("merge/u_threshold") if best else None)
    d = p.get("best.merge.distance_threshold", best.metrics.get("merge/distance_threshold") if best else None)
    mode = p.get("best.merge.mode") or (best.params.get("merge.mode") if best else None) or "u2rle"
    return f"U = {_num(u, 3)} m, distance = {_num(d, 3)} m (mode {_cell(mode)})"


def _hparam_figures(ctx: _Context, ranked: list[_Run], best: _Run | None, slug: str,
                    objective: str, higher: bool) -> list[str]:
    keys = sorted({k for t in ranked for k in t.sampled()})
    usable = [t for t in ranked if math.isfinite(t.objective)]
    if not keys:
        return ["> No sampled hyper-parameters (`sampled.*` params) in these runs.", ""]
    if len(usable) < 2:
        return ["> Fewer than two finished trials with an objective: nothing to compare.", ""]
    params = {k: [t.sampled().get(k) for t in usable] for k in keys}
    obj = [t.objective for t in usable]
    ibest = usable.index(best) if best in usable else None
    pc = plot_parallel_coordinates(params, obj, ctx.out / f"params_{slug}.png", objective, higher, ibest)
    sc = plot_param_scatter(params, obj, ctx.out / f"scatter_{slug}.png", objective, higher, ibest)
    return [f"![Parallel coordinates: each line a trial, coloured by {objective}; each axis min-max "
            f"normalised and labelled with its real range; categories as indices]({pc.name})", "",
            f"![{objective} against each sampled hyper-parameter (best trial starred)]({sc.name})", ""]


def _heatmap(ctx: _Context, parent: _Run | None, best: _Run | None, slug: str) -> list[str]:
    sources = []
    if best is not None:
        sources.append((best.run_id, "policy_search.json", "policy_heatmap.png"))
    if parent is not None:
        sources.append((parent.run_id, "best_trial/policy_search.json", "best_trial/policy_heatmap.png"))
    target = ctx.out / f"heatmap_{slug}.png"
    for run_id, js, _ in sources:
        got = _fetch(ctx.client, run_id, js, ctx.tmp / run_id)
        if got is None:
            continue
        try:
            result = PolicySearchResult.load(got)
            plot_policy_heatmap(result, target)
        except (ValueError, KeyError, TypeError) as exc:  # a non-grid search, or an older layout
            log.info("run %s: %s: no heatmap (%s)", run_id, js, exc)
            continue
        caption = (f"Merge-policy search of the best trial: validation {result.objective} over the "
                   f"(U, distance) grid; star = chosen policy, score {result.score:.4g}")
        return [f"![{caption}]({target.name})", ""]
    for run_id, _, png in sources:
        got = _fetch(ctx.client, run_id, png, ctx.tmp / run_id)
        if got is not None:
            shutil.copyfile(got, target)
            return [f"![Merge-policy search of the best trial (logged figure)]({target.name})", ""]
    return ["> The best trial has no `policy_search.json` or `policy_heatmap.png` artifact.", ""]


def _ablation_report(ctx: _Context, parent: _Run, slug: str) -> list[str]:
    lines = ["### Ablation report (artifact `report/report.md`)", ""]
    md = _fetch(ctx.client, parent.run_id, "report/report.md", ctx.tmp / parent.run_id)
    if md is None:
        lines += ["> This ablation run has no `report/report.md` artifact (did it finish?).", ""]
    else:
        lines += [_demote(_dashes(md.read_text()), 3), ""]
    png = _fetch(ctx.client, parent.run_id, "report/ablation.png", ctx.tmp / parent.run_id)
    if png is not None:
        target = ctx.out / f"ablation_{slug}.png"
        shutil.copyfile(png, target)
        lines += [f"![Ablations: mean depth error by ground-truth depth (test), from the ablation run]"
                  f"({target.name})", ""]
    return lines


def _selection_text(objective: str, best: _Run) -> str:
    """The selection rule (from the objective registry) and any fallback the best trial took."""
    rule = OBJECTIVES[objective].rule() if objective in OBJECTIVES else f"validation {objective}"
    notes = [text for key, text in (("merge/fallback", "no searchable policy was feasible: the safe fallback "
                                     "(paper 0.2 m / 5 m or merge nothing) was taken"),
                                    ("select/initial_fallback", "the initial stage's best.pt was chosen on its "
                                     "select_fallback"),
                                    ("select/refine_fallback", "the refinement stage's best.pt was chosen on its "
                                     "select_fallback (its select metric is undefined on validation)"))
             if _float(best.metrics.get(key)) == 1.0]
    return f"- **Selection rule**: {rule}" + ("; " + "; ".join(notes) if notes else "")


def _section(ctx: _Context, parent: _Run | None, trials: list[_Run]) -> tuple[str, list[str]]:
    """(heading, Markdown lines) of one parent run with its trials, or of the orphan trials."""
    slug = parent.run_id[:8] if parent is not None else "orphans"
    if parent is not None:
        kind = "Ablation" if parent.role == "ablation" else "Sweep"
        name = parent.tags.get("u2rle.sweep") or parent.name or parent.run_id[:8]
        title = f"{kind} {_cell(name)} (run {parent.run_id[:8]})"
    else:
        title = "Trial runs outside any sweep"
    objective, higher = _direction(parent, trials)
    ranked = _ranked(trials, higher)
    best, best_note = _best(parent, ranked)
    failed = [t for t in trials if t.state == "failed"]
    other = [t for t in trials if t.state not in ("finished", "failed")]
    counts = {s: sum(t.state == s for t in trials) for s in sorted({t.state for t in trials})}
    lines = [f"## {title}", ""]

    # 1. summary
    count_text = f"{len(trials)} ({len(ranked)} finished, {len(failed)} failed" + "".join(
        f", {n} {s}" for s, n in counts.items() if s not in ("finished", "failed")) + ")"
    if parent is not None:
        lines += [f"- **{kind}**: {_cell(name)} — parent run {_run_link(ctx, parent)}, "
                  f"{parent.status.lower()}, started {_when(parent.start_time)}"]
        if parent.tags.get("u2rle.space"):
            lines += [f"- **Space file**: `{_cell(parent.tags['u2rle.space'])}`"]
    lines += [f"- **Trials**: {count_text}"]
    if best is not None:
        lines += [f"- **Best trial**: `{_cell(best.trial_id)}` (run {_run_link(ctx, best)})",
                  f"- **Merge policy**: {_policy_text(parent, best)}",
                  f"- **Objective**: validation {objective} ({'max' if higher else 'min'}) = "
                  f"{_num(best.objective)}"]
        lines += [_selection_text(objective, best)]
        sampled = best.sampled()
        if sampled:
            lines += ["- **Best hyper-parameters**: " + ", ".join(f"`{_cell(k)}` = {_cell(v)}"
                                                                  for k, v in sorted(sampled.items()))]
    test = parent.stage("test/") if parent is not None else {}
    if test:
        lines += [f"- **Test (best trial)**: depth err {_num(test.get('depth_err_mean'))} m, far depth err "
                  f"{_num(test.get('far_depth_err'))} m, 2D IoU {_num(test.get('iou2d'), 2, 100.0)} %, "
                  f"3D IoU {_num(test.get('iou3d'), 2, 100.0)} %"]
    lines += [""]
    if best_note:
        lines += [f"> Note: {best_note}; the best-ranked finished trial is shown instead.", ""]
    if not ranked:
        lines += ["> **No finished trials** here: no tables or figures to show"
                  + (" (see the failed trials below)." if failed else "."), ""]

    # 2. tables
    paper = ctx.paper or {}
    sampled_keys = sorted({k for t in trials for k in t.sampled()})
    if ranked:
        lines += ["### Trials (validation, paper format)", "",
                  f"Mean depth error (m) by ground-truth depth bin (bin k: k-1 <= d < k m; bin "
                  f"{N_DEPTH_BINS}: d >= {N_DEPTH_BINS - 1} m) and 2D IoU (%), merged prediction; best "
                  f"{objective} first." + (" The paper's rows (`zind_main`) follow ours."
                                           if paper.get("zind_main") else ""), "",
                  _dashes(paper_table({t.label: t.stage("val/") for t in ranked}, paper.get("zind_main"))),
                  "",
                  "### Trials (scalar metrics and sampled hyper-parameters)", "",
                  _scalar_table(ranked, best, sampled_keys), ""]
    if best is not None:
        stages = {f"{s} [{best.trial_id}]": best.stage(p) for s, p in
                  (("initial", "val_initial/"), ("refine", "val_refine/"), ("merged", "val/"))}
        lines += ["### Best trial by stage (validation)", "",
                  _dashes(paper_table(stages, paper.get("ablation_two_stage_zind"))), ""]
    if parent is not None and test:
        stages = {f"{s} [test]": parent.stage(p) for s, p in
                  (("initial", "test_initial/"), ("refine", "test_refine/"), ("merged", "test/"))}
        lines += ["### Best trial by stage (test split)", "",
                  _dashes(paper_table(stages, paper.get("ablation_two_stage_zind"))), ""]
    if failed or other:
        lines += ["### Trials that did not finish", "",
                  "| Trial | state | run | error |", "|---|---|---|---|"]
        for t in failed + other:
            err = t.error if t.state == "failed" else MISSING
            lines += [f"| {t.label} | {t.state} | `{t.run_id[:8]}` | {_cell(err)} |"]
        lines += [""]

    # 3.-5. figures
    if ranked:
        shown = ranked[:MAX_CURVES]
        curves = plot_depth_error({t.label: t.stage("val/") for t in shown}, ctx.out / f"curves_{slug}.png",
                                  paper_rows=paper.get("zind_main"),
                                  title="Mean depth error by ground-truth depth (validation, merged)")
        lines += ["### Error against depth", "",
                  f"![Mean depth error by ground-truth depth bin, one line per trial (validation, merged)"
                  f"{f'; the best {MAX_CURVES} of {len(ranked)}' if len(ranked) > MAX_CURVES else ''}]"
                  f"({curves.name})", ""]
    if best is not None:
        lines += ["### Merge policy of the best trial", "", *_heatmap(ctx, parent, best, slug)]
    if ranked:
        lines += [f"### Hyper-parameters against the objective ({objective})", "",
                  *_hparam_figures(ctx, ranked, best, slug, objective, higher)]

    # 6. ablations
    if parent is not None and parent.role == "ablation":
        lines += _ablation_report(ctx, parent, slug)

    # run list
    lines += ["### Runs", ""]
    if parent is not None:
        lines += [f"- parent `{_cell(parent.name)}`: {_run_link(ctx, parent)} ({parent.status.lower()})"]
    for t in ranked + failed + other:
        lines += [f"- {t.label}: {_run_link(ctx, t)} ({t.state}, started {_when(t.start_time)})"]
    return title, lines + [""]


def build_report(experiment: str, tracking_uri: str, out_dir: str | Path) -> Path:
    """Write ``report.html``, ``report.md`` and their figures for an MLflow experiment.

    Args:
        experiment: the MLflow experiment's name.
        tracking_uri: ``sqlite:///PATH``, ``http://HOST:PORT``...
        out_dir: the folder to write (created).

    Returns:
        the path of ``out_dir/report.html``.

    Raises:
        ValueError: no such experiment (the message lists the existing ones), or no
            sqlite database at the URI's path.
    """
    client = _client(tracking_uri)
    exp = _experiment(client, experiment, tracking_uri)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = _load_runs(client, exp.experiment_id)
    parents, orphans = _group(runs)
    with tempfile.TemporaryDirectory(prefix="u2rle-report-") as tmp:
        ctx = _Context(client, out, Path(tmp), load_paper_tables(), tracking_uri, exp.experiment_id)
        sections = [_section(ctx, p, p.children) for p in parents]
        if orphans:
            sections.append(_section(ctx, None, orphans))

    n_trials = sum(len(p.children) for p in parents) + len(orphans)
    head = [f"# u2rle report: {_cell(experiment)}", "",
            f"MLflow experiment `{_cell(experiment)}` (id {exp.experiment_id}) at "
            f"`{_cell(_safe_uri(tracking_uri))}`; {len(parents)} parent run(s), {n_trials} trial run(s); "
            f"generated {time.strftime('%Y-%m-%d %H:%M')}. "
            "Metrics are validation values unless marked test; depth errors in metres, IoU in percent; "
            f"{MISSING} marks a missing value.", ""]
    if ctx.paper is None:
        head += [f"> The paper's own rows are not shown: `${PAPER_TABLES_ENV}` names a missing file.", ""]
    if not runs:
        head += ["> **This experiment has no runs.**", ""]
    elif not any(t.state == "finished" for t in runs):
        head += ["> **No finished trials in this experiment**: the sections below list what there is.", ""]
    if len(sections) > 1:
        head += [f"- [{title}](#{_slug(title)})" for title, _ in sections] + [""]
    markdown = "\n".join(head + [line for _, body in sections for line in body]).rstrip() + "\n"
    (out / "report.md").write_text(markdown)

    page = render_page(experiment, markdown_to_html(markdown, image_dir=out))
    path = out / "report.html"
    path.write_text(page)
    return path

