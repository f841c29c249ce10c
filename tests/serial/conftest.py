"""Shared helpers for the serial tests: recordings and a reader/emulator runner."""

from __future__ import annotations

import threading

import pytest

from imupipe.serial import PtyEmulator, SampleChunk, SerialReader
from tests.serial.records import attitude_records, raw_records, rot


def run_until_done(emu: PtyEmulator, reader: SerialReader, timeout: float = 15.0):
    """Iterate ``reader`` until the emulator has sent (and the reader read) everything."""

    def stopper():
        emu.wait_done(timeout)
        reader.stop()

    threading.Thread(target=stopper, daemon=True).start()
    chunks = list(reader)
    return SampleChunk.concat(chunks) if chunks else reader.parser.empty()


@pytest.fixture
def events():
    """A list collecting (kind, info) from SerialReader(on_event=...)."""
    out: list = []

    def cb(kind, info):
        out.append((kind, info))

    cb.list = out
    return cb


@pytest.fixture
def sh():
    """The shared helpers, as a fixture (test modules do not import conftest)."""
    import types

    return types.SimpleNamespace(
        raw_records=raw_records,
        rot=rot,
        attitude_records=attitude_records,
        run_until_done=run_until_done,
    )
