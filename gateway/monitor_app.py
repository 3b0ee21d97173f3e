"""The live view of ``gateway monitor``: a thin Textual application over
:class:`gateway.monitor.Feed` (imported only for the live view; ``--once`` needs no
Textual). It redraws from a :class:`~gateway.monitor.Snapshot` ``refresh_hz`` times a
second; q or Ctrl-C quits.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any

from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.widgets import Footer, Sparkline, Static

from .monitor import (PLOTS, Feed, Snapshot, estimate_table, fault_lines, loop_lines,
                      message_table, mode_line, plot_label)

RATE_WINDOW_S = 2.0  # the view's and the screen's rates: over the last 2 s
MODE_STYLES = {"run": "bold green", "safe": "bold red", "init": "bold yellow",
               "stopped": "bold yellow"}


class MonitorApp(App):
    """Mode and faults, loop figures, estimates against truth, message rates and ages,
    and plots of the angle and of the valve's following error."""

    TITLE = "gateway monitor"
    ENABLE_COMMAND_PALETTE = False
    CSS = """
    Screen { overflow-y: auto; }
    #title { height: 1; background: $boost; }
    #mode { height: 1; }
    #faults { height: 2; }
    #loop { height: 4; margin-bottom: 1; }
    #estimates { height: 9; margin-bottom: 1; }
    #messages { margin-bottom: 1; }
    .plot-label { height: 1; }
    Sparkline { height: 1; margin-bottom: 1; }
    """
    BINDINGS = [Binding("q", "quit", "Quit"),
                Binding("ctrl+c", "quit", "Quit", show=False, priority=True)]

    def __init__(self, feed: Feed, source: str = "", refresh_hz: float = 12.5,
                 duration_s: float | None = None) -> None:
        super().__init__()
        self.feed, self.source = feed, source
        self.refresh_hz, self.duration_s = refresh_hz, duration_s
        #: Views drawn (ticks of the refresh timer) and screen updates written.
        self.view_updates = 0
        self.screen_frames = 0
        self._ticks: deque[float] = deque()
        self._frames: deque[float] = deque()
        self.last_snapshot: Snapshot | None = None
        self._shown: dict[str, Text] = {}

    def compose(self) -> ComposeResult:
        yield Static(id="title")
        yield Static(id="mode")
        yield Static(id="faults")
        yield Static(id="loop")
        # Tables as text: a DataTable costs a core at 12 Hz, plain text a few per cent.
        yield Static(id="estimates")
        yield Static(id="messages")
        yield Static(id="angle-label", classes="plot-label")
        yield Sparkline([], id="angle")
        yield Static(id="error-label", classes="plot-label")
        yield Sparkline([], id="error")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one("#messages").styles.height = 1 + len(self.feed.state.codec.db.messages)
        self.refresh_view()
        self.set_interval(1.0 / self.refresh_hz, self.refresh_view)
        if self.duration_s is not None:
            self.set_timer(self.duration_s, self.exit)

    @staticmethod
    def _rate(times: deque) -> float | None:
        """Events per second over the last ``RATE_WINDOW_S`` (less at the start)."""
        now = time.monotonic()
        while times and times[0] < now - RATE_WINDOW_S:
            times.popleft()
        if len(times) < 2:
            return None
        return (len(times) - 1) / (now - times[0]) if now > times[0] else None

    @property
    def view_rate_hz(self) -> float | None:
        """Views drawn per second, over the last 2 s."""
        return self._rate(self._ticks)

    @property
    def screen_rate_hz(self) -> float | None:
        """Screen updates written per second (frames sent to the terminal; none when
        nothing changed), over the last 2 s."""
        return self._rate(self._frames)

    def _display(self, screen: Any, renderable: Any) -> None:
        # Textual calls this with each update of the screen (None: nothing changed).
        if renderable is not None:
            self.screen_frames += 1
            self._frames.append(time.monotonic())
        super()._display(screen, renderable)

    def _set(self, selector: str, text: Text) -> None:
        """Update a Static whose size is fixed by the CSS, when its text changed: no
        layout pass (Textual before 1.0 has no ``layout`` argument and lays out)."""
        if self._shown.get(selector) == text:
            return
        self._shown[selector] = text
        widget = self.query_one(selector, Static)
        try:
            widget.update(text, layout=False)
        except TypeError:
            widget.update(text)

    def refresh_view(self) -> None:
        snap = self.feed.snapshot()
        self.last_snapshot = snap
        self.view_updates += 1
        self._ticks.append(time.monotonic())
        rate, frames = self.view_rate_hz, self.screen_rate_hz
        title = Text(f" gateway monitor | {self.source} | ")
        if self.feed.error:
            title.append(f"{self.feed.error} | ", style="bold red")
        elif self.feed.done.is_set() and self.feed.replay:
            title.append("replay over | ", style="bold yellow")
        title.append(f"{snap.frames} frames in {snap.listening_s:.1f} s, unknown "
                     f"{snap.unknown_frames} | view "
                     + ("-" if rate is None else f"{rate:.1f}") + " Hz, screen "
                     + ("-" if frames is None else f"{frames:.1f}") + " fps")
        self._set("#title", title)
        self._set("#mode", Text(mode_line(snap), style=MODE_STYLES.get(snap.mode or "", "bold")
                 if not snap.status_stale else "bold red"))
        faults = Text("\n".join(fault_lines(snap)))
        if snap.faults:
            faults.stylize("bold red", 0, len(fault_lines(snap)[0]))
        self._set("#faults", faults)
        self._set("#loop", Text("\n".join(loop_lines(snap))))
        est = Text("\n".join(estimate_table(snap)))
        est.stylize("bold", 0, est.plain.index("\n"))
        self._set("#estimates", est)
        msgs = Text()
        for i, line in enumerate(message_table(snap)):
            style = "bold" if i == 0 else (
                "bold red" if line.endswith(("stale", "missing")) else "")
            msgs.append(line + "\n", style=style)
        msgs.rstrip()
        self._set("#messages", msgs)
        for key, label, unit in PLOTS:
            values = getattr(snap, f"{key}_plot")
            self._set(f"#{key}-label", Text(
                plot_label(f"{label} (last {self.feed.state.plot_window_s:g} s)", values, unit)))
            self.query_one(f"#{key}", Sparkline).data = list(values)

def run_app(feed: Feed, source: str = "", refresh_hz: float = 12.5,
            duration_s: float | None = None) -> MonitorApp:
    """Run the live view until q, Ctrl-C or ``duration_s``; the feed is the caller's."""
    app = MonitorApp(feed, source, refresh_hz, duration_s)
    try:
        app.run()
    except KeyboardInterrupt:  # a SIGINT from outside the terminal
        pass
    return app
