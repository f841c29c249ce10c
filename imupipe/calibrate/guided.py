"""The guided live session of ``imupipe calibrate --port``.

It reads raw samples from the board and walks the user through the six faces (each held
still until ``samples`` still samples with the right axis along gravity were received,
then it moves on by itself) and then the slow rotation (until the magnetometer data
cover ``coverage`` of the sphere). A live line on stderr shows stillness, samples to go
and coverage. Everything received is kept and analysed like an offline recording, so
the fits are exactly those of ``imupipe calibrate LOG``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np

from imupipe.algorithm import calibration_fit as cf
from imupipe.errors import DataError

#: (prompt name, axis, up?) in the order the session asks for them
POSITIONS = (
    ("Z up", 2, True, "flat on the table, components up"),
    ("Z down", 2, False, "flat on the table, upside down"),
    ("X up", 0, True, "standing on its edge, X axis pointing up"),
    ("X down", 0, False, "standing on the opposite edge, X axis pointing down"),
    ("Y up", 1, True, "standing on its side, Y axis pointing up"),
    ("Y down", 1, False, "standing on the other side, Y axis pointing down"),
)
FIELDS = ("accel", "gyro", "mag", "mag_ref", "temp")


@dataclass
class GuidedOptions:
    samples: int = 200  # still samples per face
    window: int = 25  # samples the stillness is judged over
    gyro_still_dps: float = 3.0
    accel_still_g: float = 0.02
    coverage: float = 0.8  # rotation target (fraction of sphere cells)
    min_rotation_s: float = 20.0
    max_rotation_s: float = 180.0
    max_samples: int = 500_000
    accel_per_g: float = 4096.0
    gyro_per_dps: float = 131.0


@dataclass
class Collected:
    """Everything received, in arrival order."""

    t_ns: list[np.ndarray] = field(default_factory=list)
    cols: dict[str, list[np.ndarray]] = field(default_factory=lambda: {f: [] for f in FIELDS})
    n: int = 0

    def add(self, chunk) -> None:
        self.t_ns.append(np.asarray(chunk.t_ns))
        for f in FIELDS:
            if f in chunk.columns:
                self.cols[f].append(np.asarray(chunk.columns[f]))
        self.n += len(chunk)

    def columns(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        t = np.concatenate(self.t_ns) if self.t_ns else np.empty(0, np.int64)
        out = {
            f: np.concatenate(v) for f, v in self.cols.items() if v and sum(map(len, v)) == len(t)
        }
        return t, out


class Guided:
    """One live session. ``chunks`` yields SampleChunks (the raw dialect's fields);
    ``wait`` is called before each step with its prompt (e.g. waits for Enter), or None
    to go on at once; ``out`` receives the prompts and the live line."""

    def __init__(
        self,
        chunks: Iterable,
        out: TextIO,
        wait: Callable[[str], None] | None,
        options: GuidedOptions | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.it: Iterator = iter(chunks)
        self.out = out
        self.wait = wait
        self.o = options or GuidedOptions()
        self.data = Collected()
        self.clock = clock
        self._shown = 0.0
        self._line = ""
        self._stream = self._samples()

    # ------------------------------------------------------------------ output
    def say(self, text: str) -> None:
        self._end_line()
        self.out.write(text + "\n")
        self.out.flush()

    def live(self, text: str, force: bool = False) -> None:
        now = self.clock()
        if force or now - self._shown >= 0.2:
            self._shown = now
            pad = " " * max(len(self._line) - len(text), 0)
            self.out.write("\r" + text + pad)
            self.out.flush()
            self._line = text

    def _end_line(self) -> None:
        if self._line:
            self.out.write("\n")
            self._line = ""

    def _samples(self) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
        """(index, t_ns, accel, gyro) of every sample received, one at a time (a chunk
        may hold the end of one step and the start of the next)."""
        for chunk in self.it:
            if not len(chunk):
                continue
            missing = [f for f in ("accel", "gyro") if f not in chunk.columns]
            if missing:
                raise DataError(
                    f"the board sends no {', '.join(missing)}: calibrate reads the raw "
                    "dialect (firmware/arduimu_raw)"
                )
            first = self.data.n
            self.data.add(chunk)
            if self.data.n > self.o.max_samples:
                raise DataError(f"more than {self.o.max_samples:,} samples received")
            a = np.asarray(chunk.columns["accel"], dtype=np.float64) / self.o.accel_per_g
            g = np.asarray(chunk.columns["gyro"], dtype=np.float64) / self.o.gyro_per_dps
            t = np.asarray(chunk.t_ns)
            for k in range(len(a)):
                yield first + k, int(t[k]), a[k], g[k]

    def _next(self, what: str) -> tuple[int, int, np.ndarray, np.ndarray]:
        try:
            return next(self._stream)
        except StopIteration:
            raise DataError(f"the board stopped sending during {what}") from None

    # ------------------------------------------------------------------ steps
    def run(self) -> Collected:
        n_pos = len(POSITIONS)
        for i, (name, axis, up, how) in enumerate(POSITIONS, 1):
            prompt = f"[{i}/{n_pos}] {name}: put the board {how}, and hold it still"
            self.say(prompt)
            if self.wait is not None:
                self.wait("press Enter when it is in place")
            self._hold(name, axis, up)
        if self.data.cols["mag"]:
            prompt = (
                "[rotation] turn the board slowly through all directions: every face up "
                "in turn, rolling and tipping it (about a minute)"
            )
            self.say(prompt)
            if self.wait is not None:
                self.wait("press Enter to start")
            self._rotate()
        self._end_line()
        return self.data

    def _hold(self, name: str, axis: int, up: bool) -> None:
        o = self.o
        acc = np.zeros((o.window, 3))
        gyr = np.zeros(o.window)
        seen = count = 0
        while count < o.samples:
            _, _, a, g = self._next(f"'{name}'")
            acc[seen % o.window] = a
            gyr[seen % o.window] = np.linalg.norm(g)
            seen += 1
            still = (
                seen >= o.window
                and acc.std(axis=0).max() < o.accel_still_g
                and gyr.mean() < o.gyro_still_dps
            )
            mean = acc.mean(axis=0)
            i = int(np.argmax(np.abs(mean)))
            right = i == axis and (mean[i] > 0) == up
            count = count + 1 if still and right else 0
            if not right and seen >= o.window:
                state = f"seeing {'XYZ'[i]} {'up' if mean[i] > 0 else 'down'}, not {name}"
            else:
                state = "still" if still else "moving"
            self.live(f"  {name}: {state:<24s} {o.samples - count:5d} samples to go")
        self.live(f"  {name}: done", force=True)
        self.say("")

    def _rotate(self) -> None:
        o = self.o
        idx, t_ns, _, _ = self._next("the rotation")
        start, t0 = idx, t_ns
        last_fit = -1e9
        frac = 0.0
        while True:
            idx, t_ns, _, _ = self._next("the rotation")
            elapsed = (t_ns - t0) / 1e9
            if elapsed - last_fit >= 1.0:
                last_fit = elapsed
                frac = self._coverage(start, idx + 1)
            self.live(f"  rotation: {elapsed:5.1f} s, coverage {100 * frac:3.0f} % "
                      f"(target {100 * o.coverage:.0f} %)")  # fmt: skip
            if (frac >= o.coverage and elapsed >= o.min_rotation_s) or elapsed >= o.max_rotation_s:
                self.live(f"  rotation: {elapsed:5.1f} s, coverage {100 * frac:3.0f} %", force=True)
                return

    def _coverage(self, start: int, stop: int) -> float:
        mag = np.concatenate(self.data.cols["mag"])[start:stop].astype(np.float64)
        if len(mag) < 20:
            return 0.0
        fit = cf.fit_ellipsoid(mag, model="per-axis")
        c = fit.center if fit is not None else mag.mean(axis=0)
        return cf.sphere_coverage(mag - c).fraction
