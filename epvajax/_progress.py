"""Progress display for long work: one self-overwriting line on a terminal, a widget in a
notebook, nothing otherwise.

Every progress display of epvajax (the fit's iterations, the sweep's chunks, the CLI's
"compiling ..." lines) goes through :class:`Progress`, which draws with ``tqdm.auto`` (a
text line on a terminal, an ipywidgets bar in a Jupyter notebook) and falls back to a plain
``\\r`` line where tqdm is not installed. Whether it shows is decided once, by
:func:`progress_enabled`: on when asked, off when told, and by default only when the stream
is a terminal or the code runs in a notebook kernel, so that logs, pipes and CI output stay
free of control characters.
"""

from __future__ import annotations

import shutil
import sys
import threading
import time

#: Seconds between redraws of a line whose elapsed time runs while nothing is counted
#: (a compilation): often enough to show that the program is alive.
TICK_S = 1.0


def in_notebook() -> bool:
    """Whether this process is a Jupyter (IPython) kernel: IPython already imported and its
    shell attached to a kernel. IPython is never imported here."""
    ipython = sys.modules.get("IPython")
    if ipython is None:
        return False
    try:
        shell = ipython.get_ipython()
    except Exception:  # noqa: BLE001 - a broken IPython is no notebook
        return False
    return shell is not None and getattr(shell, "kernel", None) is not None


def progress_enabled(enabled: bool | None = None, stream=None) -> bool:
    """Whether to show progress: `enabled` if given, else when `stream` (default
    ``sys.stderr``) is a terminal or the process is a notebook kernel (:func:`in_notebook`)."""
    if enabled is not None:
        return bool(enabled)
    stream = sys.stderr if stream is None else stream
    try:
        tty = bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        tty = False
    return tty or in_notebook()


def _tqdm_class():
    """``tqdm.auto.tqdm``, or ``None`` where tqdm is not installed."""
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm


def _width() -> dict:
    """tqdm's line width and screen height on a terminal: the terminal's columns less one
    (a full line would wrap and break the overwriting) and rows, from ``shutil``
    (``$COLUMNS``/``$LINES``, else 80 x 24 where the terminal reports a size of 0, as a
    pseudo-terminal without a window does: tqdm's own query then trims the line away and
    hides it). Nothing in a notebook, where tqdm reads a width as the widget's pixels."""
    if in_notebook():
        return {}
    size = shutil.get_terminal_size()
    return {"ncols": max(20, size.columns - 1), "nrows": max(4, size.lines)}


class _PlainLine:
    """The fallback renderer without tqdm: the formatted line after ``\\r``, erased to the
    end of the line."""

    def __init__(self, stream, fmt, desc, total):
        self.stream, self.bar_format, self.desc, self.total = stream, fmt, desc, total
        self.n, self.postfix, self.t0 = 0, "", time.perf_counter()

    def _text(self) -> str:
        elapsed = time.perf_counter() - self.t0
        pct = 100.0 * self.n / self.total if self.total else 0.0
        postfix = f", {self.postfix}" if self.postfix else ""
        return self.bar_format.format(desc=self.desc, n=self.n, total=self.total,
                                      percentage=pct, elapsed=f"{elapsed:.0f} s",
                                      postfix=postfix)

    def refresh(self):
        self.stream.write("\r" + self._text() + "\x1b[K")
        self.stream.flush()

    def set_postfix_str(self, text, refresh=True):
        self.postfix = text
        if refresh:
            self.refresh()

    def close(self, leave):
        self.stream.write(("\r" + self._text() + "\x1b[K\n") if leave else "\r\x1b[K")
        self.stream.flush()


class Progress:
    """One progress line (a notebook widget under Jupyter), or nothing when disabled.

    **Arguments:**

    - `desc`: what the work is (``"fit"``, ``"sweep"``), the start of the line.
    - `fmt`: the line as a ``str.format`` template over ``{desc}``, ``{n}``, ``{total}``,
      ``{percentage}``, ``{elapsed}`` and ``{postfix}`` (``", "`` + the text of
      :meth:`update`, or empty); :meth:`set_format` changes it between phases.
    - `total`: the count at completion (``None``: open-ended).
    - `enabled`: ``True``/``False``, or ``None`` for :func:`progress_enabled`'s rule.
    - `stream`: where a text line goes (default ``sys.stderr``).
    - `leave`: keep the last line when closed (else erase it).
    - `tick`: redraw every :data:`TICK_S` seconds, so that ``{elapsed}`` runs while the
      work counts nothing (a compilation).

    Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, desc: str, fmt: str = "{desc}: {n}/{total}{postfix}", *,
                 total: int | None = None, enabled: bool | None = None, stream=None,
                 leave: bool = True, tick: bool = False):
        stream = sys.stderr if stream is None else stream
        self.on = progress_enabled(enabled, stream)
        self._bar = None
        self._leave = leave
        self._stop = threading.Event()
        self._lock = threading.Lock()  # the ticker never draws a closed line
        if not self.on:
            return
        tqdm = _tqdm_class()
        if tqdm is None:
            self._bar = _PlainLine(stream, fmt, desc, total)
            self._bar.refresh()
        else:  # draws its first line itself
            self._bar = tqdm(total=total, desc=desc, bar_format=fmt, file=stream,
                             leave=leave, mininterval=0.2, **_width())
        if tick:
            threading.Thread(target=self._tick, daemon=True).start()

    def _tick(self):
        while not self._stop.wait(TICK_S):
            with self._lock:
                if self._bar is None:
                    return
                try:
                    self._bar.refresh()
                except Exception:  # noqa: BLE001 - a display must never break the work
                    return

    def set_format(self, fmt: str) -> None:
        """Change the line's template (e.g. from a "compiling ..." phase to counting)."""
        if self._bar is not None:
            self._bar.bar_format = fmt
            self._bar.refresh()

    def update(self, n: int, text: str = "") -> None:
        """Set the count to `n` and the line's ``{postfix}`` to `text`, and redraw."""
        if self._bar is None:
            return
        self._bar.n = n
        self._bar.set_postfix_str(text, refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        """End the display: the last line kept (with a newline) or erased (`leave`)."""
        self._stop.set()
        with self._lock:
            bar, self._bar = self._bar, None
        if bar is None:
            return
        if isinstance(bar, _PlainLine):
            bar.close(self._leave)
        else:
            bar.close()

    @classmethod
    def status(cls, text: str, *, enabled: bool | None = None, stream=None) -> Progress:
        """A transient line ``text ... elapsed`` for work that counts nothing (a
        compilation, one long solve), erased when closed: ``with Progress.status(...):``."""
        return cls(text, "{desc} ... {elapsed}", enabled=enabled, stream=stream, leave=False,
                   tick=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
