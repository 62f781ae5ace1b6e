"""One experiment as one self-contained page (`transfer report`): plain HTML with its pictures and
videos beside it under relative links, no framework, no network, readable offline. A few lines of
plain script record on the page whether every image and video loaded (`#resource-check`), which a
browser test reads back."""

from __future__ import annotations

import html
import json
from dataclasses import dataclass, field

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1400px; padding: 0 1em; color: #222; }
.wide { overflow-x: auto; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 0.9em; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: left; }
td.num { text-align: right; white-space: nowrap; } small { color: #666; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; max-width: 100%; }
figure img, figure video { max-width: 560px; border: 1px solid #ccc; }
pre { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
.meta { color: #555; }
"""

# Every <img> and <video> reports whether it loaded; the page writes the tally into #resource-check.
CHECK = """
function tally() {
  const failed = [];
  for (const img of document.images) { if (!img.complete || img.naturalWidth === 0) failed.push(img.getAttribute('src')); }
  for (const v of document.querySelectorAll('video')) { if (v.readyState < 1 || v.error) failed.push(v.getAttribute('src')); }
  const n = document.images.length + document.querySelectorAll('video').length;
  document.getElementById('resource-check').textContent = JSON.stringify({resources: n, failed: failed});
}
window.addEventListener('load', () => {
  const videos = [...document.querySelectorAll('video')];
  Promise.all(videos.map(v => v.readyState >= 1 ? null : new Promise(done => {
    v.addEventListener('loadedmetadata', done); v.addEventListener('error', done);
  }))).then(tally);
});
"""


@dataclass(frozen=True)
class Picture:
    caption: str
    src: str  # relative to the page


@dataclass(frozen=True)
class Video:
    caption: str
    mp4: str  # relative to the page
    gif: str


@dataclass(frozen=True)
class Page:
    title: str
    commit: str
    made: str  # when the page was written
    table: str  # transfer.report.table.to_html
    commands: list[str]
    pictures: list[Picture] = field(default_factory=list)
    videos: list[Video] = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)  # codebook.json: per agent, perplexity and dead codes


def _figures(pictures: list[Picture]) -> str:
    return "\n".join(
        f'<figure><img src="{html.escape(p.src)}" alt="{html.escape(p.caption)}">'
        f"<figcaption>{html.escape(p.caption)}</figcaption></figure>"
        for p in pictures
    )


def _videos(videos: list[Video]) -> str:
    return "\n".join(
        f'<figure><video src="{html.escape(v.mp4)}" controls loop muted preload="metadata" '
        f'poster=""></video><figcaption>{html.escape(v.caption)} (<a href="{html.escape(v.gif)}">GIF</a>)'
        "</figcaption></figure>"
        for v in videos
    )


def _number(value: object) -> str:
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def _diagnostics(diag: dict) -> str:
    if not diag:
        return "<p>No codebook agent in these sweeps.</p>"
    keys = sorted({k for v in diag.values() for k in v if not isinstance(v[k], list | dict)})
    head = "".join(f"<th>{html.escape(k)}</th>" for k in ("agent", *keys))
    rows = "".join(
        "<tr><td>"
        + html.escape(name)
        + "</td>"
        + "".join(f"<td>{html.escape(_number(v.get(k, '')))}</td>" for k in keys)
        + "</tr>"
        for name, v in diag.items()
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>"


def render_page(p: Page) -> str:
    """The page's HTML, from its parts (pure: the same parts give the same bytes)."""
    commands = html.escape("\n".join(p.commands))
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(p.title)}</title>
<style>{STYLE}</style></head>
<body>
<h1>{html.escape(p.title)}</h1>
<p class="meta">Made {html.escape(p.made)} from the registry alone, code {html.escape(p.commit)}.</p>
<h2>Results</h2>
<div class="wide">{p.table}</div>
<h2>Curves and maps</h2>
{_figures(p.pictures)}
<h2>Codebook diagnostics</h2>
<div class="wide">{_diagnostics(p.diagnostics)}</div>
<h2>Episodes</h2>
{_videos(p.videos) or "<p>No video.</p>"}
<h2>Commands</h2>
<pre>{commands}</pre>
<pre id="resource-check" hidden>pending</pre>
<script>{CHECK}</script>
</body></html>
"""


def diagnostics_of(codebook_json: str) -> dict:
    """`plot`'s codebook.json, its per-agent numbers only (the usage vectors are the heatmap's)."""
    doc = json.loads(codebook_json)
    return {name: {k: v for k, v in stats.items() if not isinstance(v, list)} for name, stats in doc.items()}
