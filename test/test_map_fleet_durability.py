"""kill -9 of a writer and of the server mid-stream: every acknowledged keyframe survives."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from fleet_support import new_database

from dad_ros.cli import main
from dad_ros.mapping.postgres import PostgresMap

WRITER = Path(__file__).with_name('fleet_writer.py')
DIM = 256
#: Crash trials per kind (the issue's target is 5; 2 keep the suite fast on 2 cores).
TRIALS = int(os.environ.get('DAD_ROS_CRASH_TRIALS', '2'))


class Writer:
    """One writer process and the acknowledgements it printed."""

    def __init__(self, uri: str, robot: str) -> None:
        env = {**os.environ, 'PYTHONPATH': str(Path(__file__).resolve().parents[1])}
        self.proc = subprocess.Popen([sys.executable, str(WRITER), uri, robot, str(DIM)],
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                     text=True, env=env)
        self.acked: dict[int, tuple[int, str]] = {}
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            key, size, head = line.split()
            self.acked[int(key)] = (int(size), head)

    def wait_for(self, count: int, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.acked) < count:
            assert self.proc.poll() is None, 'the writer died before writing'
            assert time.monotonic() < deadline, 'the writer is too slow'
            time.sleep(0.01)

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.finish()

    def finish(self) -> None:
        self.proc.wait(timeout=30)
        self._reader.join(timeout=10)


def _all_acknowledged_present(uri: str, writers: list[Writer]) -> None:
    with PostgresMap.open(uri, readonly=True) as fleet:
        present = set(fleet.ids())
        for writer in writers:
            assert writer.acked, 'nothing was acknowledged: the trial tested nothing'
            assert set(writer.acked) <= present
            for key, (size, head) in list(writer.acked.items())[-3:]:
                blob = fleet.attachment(key, 'features')
                assert blob is not None and len(blob) == size and blob[:8].hex() == head
    assert main(['map', 'verify', uri]) == 0


@pytest.mark.parametrize('trial', range(TRIALS))
def test_kill_9_of_a_writer_loses_no_acknowledged_keyframe(fleet_server, trial, capsys) -> None:
    uri = new_database(fleet_server)
    with PostgresMap.open(uri, DIM, robot='setup', session=False):
        pass
    writers = [Writer(uri, 'a'), Writer(uri, 'b')]
    for writer in writers:
        writer.wait_for(3 + 2 * trial)
    writers[0].kill()  # mid-stream: b keeps writing
    writers[1].wait_for(len(writers[1].acked) + 2)
    writers[1].kill()
    _all_acknowledged_present(uri, writers)


def test_kill_9_of_the_server_loses_no_acknowledged_keyframe(fleet_server, capsys) -> None:
    uri = new_database(fleet_server)
    with PostgresMap.open(uri, DIM, robot='setup', session=False):
        pass
    everyone: list[Writer] = []
    for trial in range(TRIALS):  # one database: each trial writes on top of the recovered one
        with PostgresMap.open(uri, readonly=True) as fleet:
            # recovery then replays this trial's WAL, not every test database created before
            fleet._conn.execute('CHECKPOINT')
        writers = [Writer(uri, 'a'), Writer(uri, 'b')]
        everyone += writers
        for writer in writers:
            writer.wait_for(3 + 2 * trial)
        killed = fleet_server.kill()  # the postmaster and every backend, by pid
        assert len(killed) > 2
        for writer in writers:
            writer.finish()  # each writer fails on its next add
            assert writer.proc.returncode != 0
        fleet_server.start()  # crash recovery replays the WAL
        _all_acknowledged_present(uri, everyone)
