"""Small labelled plots as inline SVG for the report page: axes with ticks, counts, a title with the
number of values; no script, no external URL, text escaped."""

from __future__ import annotations

import html

import numpy as np

W, H = 380, 210
LEFT, RIGHT, TOP, BOTTOM = 48, 12, 26, 40  # plot margins (px)


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values covering [lo, hi]."""
    span = hi - lo
    if span <= 0:
        return [lo]
    raw = span / n
    step = min((m * 10 ** np.floor(np.log10(raw)) for m in (1, 2, 2.5, 5, 10)), key=lambda s: abs(s - raw))
    first = np.ceil(lo / step) * step
    return [float(v) for v in np.arange(first, hi + step * 1e-9, step)]


def _label(value: float) -> str:
    return f"{value:g}" if abs(value) < 1e4 else f"{value:.3g}"


def svg_histogram(values, lo: float, hi: float, xlabel: str, title: str, bins: int = 36,
                  marks: tuple[tuple[float, str], ...] = (), check: str = "") -> str:
    """A histogram of ``values`` over [lo, hi] with labelled x and y (count) axes; values outside the
    range are counted in the title. ``marks``: vertical dashed lines (x, label), e.g. a grid's edge."""
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    counts, edges = np.histogram(values, bins=bins, range=(lo, hi))
    outside = int(len(values) - counts.sum())
    top = max(int(counts.max()) if len(counts) else 0, 1)
    pw, ph = W - LEFT - RIGHT, H - TOP - BOTTOM

    def x_of(v: float) -> float:
        return LEFT + (v - lo) / (hi - lo) * pw

    def y_of(c: float) -> float:
        return TOP + ph - c / top * ph

    parts = [f'<svg width="{W}" height="{H}" viewBox="0 0 {W} {H}" '
             f'role="img" data-check="plot-{html.escape(check)}" font-family="sans-serif" font-size="10">',
             f'<text x="{W / 2}" y="14" text-anchor="middle" font-size="11">{html.escape(title)} '
             f'(n = {len(values)}{f", {outside} outside the axis" if outside else ""})</text>']
    for c, a, b in zip(counts, edges[:-1], edges[1:], strict=True):
        if c:
            parts.append(f'<rect x="{x_of(a):.1f}" y="{y_of(c):.1f}" width="{max(x_of(b) - x_of(a) - 0.5, 0.5):.1f}" '
                         f'height="{TOP + ph - y_of(c):.1f}" fill="#2b6cb0"><title>{_label(a)} to {_label(b)}: '
                         f'{int(c)}</title></rect>')
    parts.append(f'<line x1="{LEFT}" y1="{TOP + ph}" x2="{LEFT + pw}" y2="{TOP + ph}" stroke="#333"/>'
                 f'<line x1="{LEFT}" y1="{TOP}" x2="{LEFT}" y2="{TOP + ph}" stroke="#333"/>')
    for v in _ticks(lo, hi):
        parts.append(f'<line x1="{x_of(v):.1f}" y1="{TOP + ph}" x2="{x_of(v):.1f}" y2="{TOP + ph + 4}" stroke="#333"/>'
                     f'<text x="{x_of(v):.1f}" y="{TOP + ph + 15}" text-anchor="middle">{_label(v)}</text>')
    for c in _ticks(0, top, 4):
        if c == int(c):
            parts.append(f'<line x1="{LEFT - 4}" y1="{y_of(c):.1f}" x2="{LEFT}" y2="{y_of(c):.1f}" stroke="#333"/>'
                         f'<text x="{LEFT - 6}" y="{y_of(c) + 3:.1f}" text-anchor="end">{int(c)}</text>')
    parts.append(f'<text x="{LEFT + pw / 2}" y="{H - 6}" text-anchor="middle">{html.escape(xlabel)}</text>'
                 f'<text x="12" y="{TOP + ph / 2}" text-anchor="middle" transform="rotate(-90 12 {TOP + ph / 2})">'
                 'count</text>')
    for x, label in marks:
        if lo <= x <= hi:
            parts.append(f'<line x1="{x_of(x):.1f}" y1="{TOP}" x2="{x_of(x):.1f}" y2="{TOP + ph}" stroke="#c05621" '
                         f'stroke-dasharray="4 3"/><text x="{x_of(x) + 3:.1f}" y="{TOP + 10}" fill="#c05621">'
                         f'{html.escape(label)}</text>')
    return "".join(parts) + "</svg>"
