"""Headless top-view rendering of quadrotor swarms, plus GIF / MP4 writers.

The renderer draws the world from above: wall boxes (dark grey), goals (small
green squares), agents (blue discs, red when collided, darker rim when the goal
is reached) and, for small swarms, a thin grey line from each agent to its goal.
With a safety filter, agents whose command the filter changed this step get a
gold ring and agents it made apply their backup (braking) law a magenta square;
``header=True`` puts the title, the clock and running counters in a strip above
the map, so no text covers it.
Colours follow the paper's figures: agents RGB(102,153,204), goals
RGB(102,204,153).

Design notes (why it looks the way it does):

* Only ``matplotlib.figure.Figure`` + ``FigureCanvasAgg`` are used, never
  ``pyplot``: pyplot keeps global state (current figure, GUI backend), which is
  neither thread-safe nor headless-safe.  Each ``SwarmRenderer`` owns its own
  figure and canvas, so there is no shared pyplot state between renderers
  (still, do not use one renderer from two threads at once).
* The figure is built once.  Static content (axes, walls) is rasterised once and
  cached with ``copy_from_bbox``; each frame restores that background and draws
  only the dynamic ("animated") artists, whose data is updated in place with
  ``set_offsets`` / ``set_facecolors``.  This keeps a 256-agent frame well below
  the 60 ms target even with many walls.
* The axes fill the whole canvas and the canvas has the world's aspect ratio,
  so world coordinates map linearly onto pixels (square aspect, no margins).
* Agents are discs in data units (``EllipseCollection(units='xy')``) so their
  drawn size is the physical radius; when that would be under ~3 px (large
  worlds), they are drawn as fixed-size ~3 px markers instead so they remain
  visible.
* ``imageio`` is imported lazily inside the writers so that importing this module
  (e.g. inside the environment) does not require it.
"""

from __future__ import annotations

import importlib.util
import os
import pathlib
import shutil
import subprocess
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import EllipseCollection, LineCollection, PolyCollection
from matplotlib.figure import Figure

__all__ = ["SwarmRenderer", "write_gif", "write_mp4", "ffmpeg_available"]

# Paper colours (RGBA floats).
AGENT_RGBA = np.array([102 / 255, 153 / 255, 204 / 255, 1.0])
AGENT_EDGE_RGBA = np.array([40 / 255, 70 / 255, 110 / 255, 1.0])  # thin rim, all agents
REACHED_EDGE_RGBA = np.array([10 / 255, 25 / 255, 60 / 255, 1.0])  # darker, thicker rim
COLLIDED_RGBA = np.array([220 / 255, 30 / 255, 30 / 255, 1.0])  # in collision now
EVER_COLLIDED_RGBA = np.array([245 / 255, 150 / 255, 40 / 255, 1.0])  # collided earlier in the episode
GOAL_RGBA = np.array([102 / 255, 204 / 255, 153 / 255, 1.0])
MODIFIED_RGBA = np.array([235 / 255, 170 / 255, 0.0, 1.0])  # ring: the filter changed this agent's command
BACKUP_RGBA = np.array([200 / 255, 0.0, 200 / 255, 1.0])  # square: the filter applied the backup law
GOAL_EDGE_RGBA = np.array([30 / 255, 120 / 255, 70 / 255, 1.0])
WALL_RGBA = (0.25, 0.25, 0.25, 1.0)
LINE_RGBA = (0.55, 0.55, 0.55, 0.6)

_DPI = 100.0  # pixels per inch of the Agg canvas; fixes the points->pixels ratio
_MIN_AGENT_PX = 3.0  # below this diameter, draw agents as fixed-size markers
_MAX_GOAL_LINES = 64  # agent->goal lines clutter the view beyond this many agents


def _px_to_pt(px: float) -> float:
    return px * 72.0 / _DPI


def _xy(a: np.ndarray, name: str) -> np.ndarray:
    """(N, 2) float view of the x, y columns of an (N, 2) or (N, 3) array."""
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return np.zeros((0, 2))
    if a.ndim != 2 or a.shape[1] < 2:
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3), got {a.shape}")
    return a[:, :2]


class SwarmRenderer:
    """Top-view renderer of a swarm in a rectangular world with box walls.

    Parameters
    ----------
    area:
        ``(xmin, ymin, xmax, ymax)`` of the world, metres.
    walls:
        ``(W, 4)`` array of axis-aligned boxes ``[xmin, ymin, xmax, ymax]``; ``W`` may be 0.
    agent_radius:
        Agent radius in metres (drawn to scale when at least ~3 px wide).
    size_px:
        Size in pixels of the longer side of the image; the other side follows
        the world's aspect ratio.
    title:
        Optional fixed first line of the overlay text.
    legend:
        Add a strip under the map with the legend (agent, reached, in collision, collided before,
        goal; with ``filter_legend`` a second row: modified by the filter, backup); the frame is
        then taller than the map.
    header:
        Put the title, the step and the ``text`` of each frame in a strip above the map (``header``
        lines of text) instead of a box on the map; the frame is then taller than the map.
    filter_legend:
        Add the filter's marks (modified ring, backup square) to the legend (a second row).
    min_agent_px:
        Agents narrower than this many pixels are drawn as markers of this size (not to scale).
    """

    def __init__(
        self,
        area: tuple[float, float, float, float],
        walls: np.ndarray,
        agent_radius: float,
        *,
        size_px: int = 640,
        title: str | None = None,
        legend: bool = False,
        min_agent_px: float = _MIN_AGENT_PX,
        header: int | bool = 0,
        filter_legend: bool = False,
    ) -> None:
        xmin, ymin, xmax, ymax = (float(v) for v in area)
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"area must satisfy xmin < xmax and ymin < ymax, got {area!r}")
        if size_px < 16:
            raise ValueError(f"size_px too small: {size_px}")
        self.area = (xmin, ymin, xmax, ymax)
        self.agent_radius = float(agent_radius)
        self.title = title

        width_m, height_m = xmax - xmin, ymax - ymin
        scale = size_px / max(width_m, height_m)  # pixels per metre, same on both axes
        self._w_px = max(1, int(round(width_m * scale)))
        self._h_px = max(1, int(round(height_m * scale)))
        self._px_per_m = scale

        header_lines = 3 if header is True else int(header or 0)
        if header_lines < 0:
            raise ValueError(f"header must be a non-negative number of lines, got {header!r}")
        strip_px = (44 if filter_legend else 26) if legend else 0
        header_px = 6 + 14 * header_lines if header_lines else 0
        total_h = self._h_px + strip_px + header_px
        self._fig = Figure(figsize=(self._w_px / _DPI, total_h / _DPI), dpi=_DPI, facecolor="white")
        self._canvas = FigureCanvasAgg(self._fig)
        # Axes fill the canvas between the strips: linear world->pixel mapping, no wasted margin.
        ax = self._fig.add_axes((0.0, strip_px / total_h, 1.0, self._h_px / total_h))
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_facecolor("white")
        for spine in ax.spines.values():
            spine.set_edgecolor((0.6, 0.6, 0.6))
        self._ax = ax

        # Walls: one collection of rectangles, static (part of the cached background).
        walls = np.asarray(walls, dtype=float).reshape(-1, 4)
        if len(walls):
            x0, y0, x1, y1 = walls.T
            verts = np.stack(
                [np.stack([x0, y0], -1), np.stack([x1, y0], -1), np.stack([x1, y1], -1), np.stack([x0, y1], -1)], axis=1
            )  # (W, 4, 2)
            ax.add_collection(
                PolyCollection(verts, facecolors=[WALL_RGBA], edgecolors="none", antialiased=False, zorder=1)
            )

        # ----- dynamic artists (animated=True: excluded from the cached background) -----
        empty = np.zeros((0, 2))
        self._lines = LineCollection([], colors=[LINE_RGBA], linewidths=0.6, zorder=2, animated=True)
        ax.add_collection(self._lines)

        diam_px = 2.0 * self.agent_radius * scale
        self._agents_as_markers = diam_px < min_agent_px
        # Goals: squares about 75% of the agent diameter, clamped to a visible 3..10 px.
        goal_px = float(np.clip(0.75 * diam_px, 3.0, 10.0))
        self._goals = ax.scatter(
            empty[:, 0],
            empty[:, 1],
            s=_px_to_pt(goal_px) ** 2,
            marker="s",
            c=[GOAL_RGBA],
            edgecolors=[GOAL_EDGE_RGBA],
            linewidths=0.5 if goal_px >= 5 else 0.0,
            zorder=3,
            animated=True,
        )
        if self._agents_as_markers:
            # Large world: fixed ~3 px dots; edges would hide the colour at this size.
            self._agents = ax.scatter(
                empty[:, 0],
                empty[:, 1],
                s=_px_to_pt(min_agent_px) ** 2,
                marker="o",
                c=[AGENT_RGBA],
                linewidths=0.0,
                zorder=4,
                animated=True,
            )
            self._edge_width = 0.0
            self._reached_edge_width = 0.0
        else:
            # Scalar width/height broadcast over any number of offsets, so N may vary per frame.
            d = 2.0 * self.agent_radius
            self._agents = EllipseCollection(
                d,
                d,
                0.0,
                units="xy",
                offsets=empty,
                offset_transform=ax.transData,
                facecolors=[AGENT_RGBA],
                edgecolors=[AGENT_EDGE_RGBA],
                linewidths=0.5,
                zorder=4,
                animated=True,
            )
            ax.add_collection(self._agents)
            self._edge_width = 0.5 if diam_px >= 6 else 0.0
            self._reached_edge_width = 1.5 if diam_px >= 8 else 1.0

        # The filter's marks (fixed pixel size: visible at any world scale), drawn over the agents.
        ring_px = max(2.0 * diam_px if not self._agents_as_markers else 2.0 * min_agent_px, 9.0)
        self._modified = ax.scatter(
            empty[:, 0],
            empty[:, 1],
            s=_px_to_pt(ring_px) ** 2,
            marker="o",
            facecolors="none",
            edgecolors=[MODIFIED_RGBA],
            linewidths=1.3,
            zorder=5,
            animated=True,
        )
        self._backup = ax.scatter(
            empty[:, 0],
            empty[:, 1],
            s=_px_to_pt(ring_px + 2.0) ** 2,
            marker="s",
            facecolors="none",
            edgecolors=[BACKUP_RGBA],
            linewidths=1.6,
            zorder=6,
            animated=True,
        )
        self._header_lines = header_lines
        if header_lines:
            # Text above the map, in its own axes: never over the agents.
            hax = self._fig.add_axes((0.0, (strip_px + self._h_px) / total_h, 1.0, header_px / total_h))
            hax.set_axis_off()
            self._text = hax.text(
                0.01,
                0.5,
                "",
                transform=hax.transAxes,
                ha="left",
                va="center",
                fontsize=9,
                family="monospace",
                zorder=5,
                animated=True,
                linespacing=1.15,
            )
        else:
            self._text = ax.text(
                0.01,
                0.99,
                "",
                transform=ax.transAxes,
                ha="left",
                va="top",
                fontsize=9,
                family="monospace",
                zorder=7,
                animated=True,
                bbox=dict(boxstyle="round,pad=0.2", facecolor="white", edgecolor="none", alpha=0.7),
            )
        self._dynamic = (self._lines, self._goals, self._agents, self._modified, self._backup, self._text)
        if legend:
            self._draw_legend(strip_px / total_h, filter_legend)

        # Rasterise the static part once and keep it for every frame.
        self._canvas.draw()
        self._background = self._canvas.copy_from_bbox(self._fig.bbox)
        self._closed = False

    def _draw_legend(self, height_frac: float, filter_legend: bool = False) -> None:
        """Static legend in the strip under the map (part of the cached background)."""
        lax = self._fig.add_axes((0.0, 0.0, 1.0, height_frac))
        lax.set_xlim(0, 1)
        lax.set_ylim(0, 1)
        lax.set_axis_off()
        entries = [
            ("agent", AGENT_RGBA, AGENT_EDGE_RGBA, "o"),
            ("reached goal", AGENT_RGBA, REACHED_EDGE_RGBA, "o"),
            ("in collision", COLLIDED_RGBA, COLLIDED_RGBA, "o"),
            ("collided before", EVER_COLLIDED_RGBA, EVER_COLLIDED_RGBA, "o"),
            ("goal", GOAL_RGBA, GOAL_EDGE_RGBA, "s"),
        ]
        x = 0.015
        fs = 8 if self._w_px >= 500 else 6
        step = 0.98 / len(entries)
        y = 0.72 if filter_legend else 0.5
        for label, face, edge, marker in entries:
            lax.scatter(
                [x],
                [y],
                s=_px_to_pt(9) ** 2,
                marker=marker,
                c=[face],
                edgecolors=[edge],
                linewidths=2.0 if label == "reached goal" else 0.5,
            )
            lax.text(x + 0.018, y, label, va="center", ha="left", fontsize=fs)
            x += step
        if filter_legend:
            for i, (label, edge, marker) in enumerate(
                [
                    ("filter modified its command", MODIFIED_RGBA, "o"),
                    ("filter applied its backup (brake)", BACKUP_RGBA, "s"),
                ]
            ):
                x = 0.015 + 2 * step * i
                lax.scatter(
                    [x],
                    [0.26],
                    s=_px_to_pt(11) ** 2,
                    marker=marker,
                    facecolors="none",
                    edgecolors=[edge],
                    linewidths=1.5,
                )
                lax.text(x + 0.018, 0.26, label, va="center", ha="left", fontsize=fs)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Shape ``(H, W, 3)`` of the frames returned by :meth:`frame`."""
        h, w = self._canvas.get_width_height()[::-1]
        return (h, w, 3)

    def frame(
        self,
        positions: np.ndarray,
        goals: np.ndarray,
        *,
        collided: np.ndarray | None = None,
        reached: np.ndarray | None = None,
        step: int | None = None,
        text: str | None = None,
        ever_collided: np.ndarray | None = None,
        modified: np.ndarray | None = None,
        backup: np.ndarray | None = None,
    ) -> np.ndarray:
        """Render one frame and return it as an RGB ``uint8`` array ``(H, W, 3)``.

        ``positions`` and ``goals`` are ``(N, 2)`` or ``(N, 3)`` (only x, y are used).
        ``collided`` / ``reached`` / ``ever_collided`` are optional boolean masks of length ``N``
        (in collision now: red; collided earlier in the episode: orange). ``modified`` / ``backup``
        mark the agents whose command the safety filter changed this step (gold ring) or replaced
        by the backup law (magenta square; drawn instead of the ring).
        """
        if self._closed:
            raise RuntimeError("SwarmRenderer is closed")
        pos = _xy(positions, "positions")
        gol = _xy(goals, "goals")
        n = len(pos)
        col = np.zeros(n, bool) if collided is None else np.asarray(collided, bool).reshape(n)
        rch = np.zeros(n, bool) if reached is None else np.asarray(reached, bool).reshape(n)

        ever = np.zeros(n, bool) if ever_collided is None else np.asarray(ever_collided, bool).reshape(n)
        # Colours per agent, vectorised: in collision now > collided before > base colour.
        face = np.where(col[:, None], COLLIDED_RGBA, np.where(ever[:, None], EVER_COLLIDED_RGBA, AGENT_RGBA))
        self._agents.set_offsets(pos)
        self._agents.set_facecolors(face)
        if not self._agents_as_markers:
            self._agents.set_edgecolors(np.where(rch[:, None], REACHED_EDGE_RGBA, AGENT_EDGE_RGBA))
            self._agents.set_linewidths(np.where(rch, self._reached_edge_width, self._edge_width))
        elif rch.any():
            # Markers are too small for a rim; show reached agents darker instead.
            self._agents.set_facecolors(np.where((rch & ~col)[:, None], REACHED_EDGE_RGBA, face))

        self._goals.set_offsets(gol)
        mod = np.zeros(n, bool) if modified is None else np.asarray(modified, bool).reshape(n)
        bak = np.zeros(n, bool) if backup is None else np.asarray(backup, bool).reshape(n)
        self._modified.set_offsets(pos[mod & ~bak] if n else pos)
        self._modified.set_visible(bool((mod & ~bak).any()))
        self._backup.set_offsets(pos[bak] if n else pos)
        self._backup.set_visible(bool(bak.any()))

        if 0 < n <= _MAX_GOAL_LINES and len(gol) == n:
            self._lines.set_segments(np.stack([pos, gol], axis=1))
            self._lines.set_visible(True)
        else:
            self._lines.set_visible(False)

        lines = []
        if self.title:
            lines.append(self.title)
        if self._header_lines:  # header strip: "step k   <text>" (more text lines below it)
            first, *rest = str(text or "").split("\n")
            clock = f"step {int(step):>5}   " if step is not None else ""
            lines += [ln for ln in [clock + first, *rest] if ln.strip()]
        else:
            if step is not None:
                lines.append(f"step {int(step)}")
            if text:
                lines.append(str(text))
        self._text.set_text("\n".join(lines))
        self._text.set_visible(bool(lines))

        # Blit: restore the cached static background, draw only what changed.
        self._canvas.restore_region(self._background)
        renderer = self._canvas.get_renderer()
        for artist in self._dynamic:
            if artist.get_visible():
                artist.draw(renderer)
        rgba = np.asarray(self._canvas.buffer_rgba())
        return np.ascontiguousarray(rgba[..., :3])  # copy: the buffer is reused next frame

    def close(self) -> None:
        """Release the figure (safe to call more than once)."""
        if not self._closed:
            self._fig.clear()
            self._closed = True
            self._background = None

    def __enter__(self) -> "SwarmRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- writers


def _stack_frames(frames: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """Validate frames and stack them into a ``(T, H, W, C)`` uint8 array."""
    if isinstance(frames, np.ndarray):
        arr = frames
        if arr.ndim == 3:  # a single (T, H, W) grey stack is ambiguous; require explicit frames
            arr = arr[..., None]
        if arr.ndim != 4 or arr.shape[0] == 0:
            raise ValueError(f"expected frames of shape (T, H, W, C) with T > 0, got {arr.shape}")
    else:
        frames = list(frames)
        if not frames:
            raise ValueError("no frames to write")
        shapes = {np.shape(f) for f in frames}
        if len(shapes) != 1:
            raise ValueError(f"all frames must have the same shape, got {sorted(shapes)}")
        arr = np.stack([np.asarray(f) for f in frames])
        if arr.ndim != 4:
            raise ValueError(f"expected frames of shape (H, W, C), got {arr.shape[1:]}")
    if arr.shape[-1] not in (3, 4):
        raise ValueError(f"frames must be RGB or RGBA, got {arr.shape[-1]} channels")
    if arr.dtype != np.uint8:
        if np.issubdtype(arr.dtype, np.floating) and arr.max(initial=0) <= 1.0:
            arr = arr * 255.0  # float images in [0, 1]
        arr = np.clip(arr, 0, 255).astype(np.uint8)
    return arr


def write_gif(frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, fps: float = 10.0) -> pathlib.Path:
    """Write an infinitely looping animated GIF and return its path.

    Raises ``ValueError`` for an empty frame list or frames of different shapes.
    Note: GIF stores delays in 1/100 s, and Pillow merges identical consecutive
    frames (adding their durations), so a static scene yields fewer frames.
    """
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    arr = _stack_frames(frames)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import imageio  # lazy: only needed when writing

    try:
        import imageio.v3 as iio  # imageio >= 2.16; pillow plugin takes duration in ms
    except ImportError:
        iio = None
    if iio is not None:
        iio.imwrite(path, arr, extension=".gif", duration=1000.0 / fps, loop=0)
    else:  # old imageio: legacy v2 API, duration in seconds
        imageio.mimsave(str(path), list(arr), format="GIF", duration=1.0 / fps, loop=0)
    return path


def _ffmpeg_exe() -> str | None:
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        try:
            import imageio_ffmpeg

            return imageio_ffmpeg.get_ffmpeg_exe()
        except Exception:  # package present but no usable binary
            return None
    return None


def ffmpeg_available() -> bool:
    """True when an ffmpeg binary is on PATH or provided by ``imageio-ffmpeg``."""
    return _ffmpeg_exe() is not None


def write_mp4(
    frames: Sequence[np.ndarray] | np.ndarray, path: str | os.PathLike, fps: float = 10.0
) -> pathlib.Path | None:
    """Write an H.264 (or MPEG-4 fallback) MP4 and return its path.

    Returns ``None`` and writes nothing when ffmpeg is not available. Frames are
    piped raw to ffmpeg (no dependence on imageio's optional plugins); odd frame
    sizes are padded to even ones, which yuv420p requires.
    """
    exe = _ffmpeg_exe()
    if exe is None:
        return None
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    arr = _stack_frames(frames)[..., :3]
    arr = np.ascontiguousarray(arr)
    t, h, w, _ = arr.shape
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    base = [
        exe,
        "-y",
        "-loglevel",
        "error",
        "-f",
        "rawvideo",
        "-pix_fmt",
        "rgb24",
        "-s",
        f"{w}x{h}",
        "-r",
        f"{fps:g}",
        "-i",
        "-",
        "-vf",
        "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        "-pix_fmt",
        "yuv420p",
        "-an",
    ]
    errors = []
    for codec in ("libx264", "mpeg4"):  # some ffmpeg builds lack libx264
        proc = subprocess.run(base + ["-c:v", codec, str(path)], input=arr.tobytes(), capture_output=True)
        if proc.returncode == 0:
            return path
        errors.append(f"{codec}: {proc.stderr.decode(errors='replace').strip()}")
    raise RuntimeError("ffmpeg failed to write " + str(path) + ":\n" + "\n".join(errors))
