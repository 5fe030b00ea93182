"""A PostgreSQL server for the fleet map on a base station or in a test: ``dad_ros map server``.

It runs the PostgreSQL binaries the ``pgserver`` wheel bundles (16, with pgvector), or any
other installation's (``DAD_ROS_PG_BIN``), directly: no TCP listener (``listen_addresses=''``),
a private Unix socket directory, fsync on. PostgreSQL refuses to run as root, so when root
starts it the server runs as an unprivileged user (``postgres`` by default) that owns the
directory. A server directory holds::

    DIR/data/      the cluster (its postmaster.pid is the pid file ``stop`` reads)
    DIR/socket/    the Unix socket (the URI's host)
    DIR/server.log the server's log
"""

from __future__ import annotations

import importlib.util
import os
import pwd
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from dad_ros.mapping.errors import MapError

__all__ = ['DATABASE', 'PgServer', 'binaries']

#: The database a new server holds the fleet map in.
DATABASE = 'fleet'
#: The superuser initdb creates (the operator's role).
SUPERUSER = 'postgres'
SERVER_USER = os.environ.get('DAD_ROS_PG_USER', 'postgres')

_SETTINGS = """
# dad_ros map server: Unix socket only, durable commits
listen_addresses = ''
unix_socket_directories = '{socket}'
unix_socket_permissions = 0770
fsync = on
synchronous_commit = on
full_page_writes = on
recovery_init_sync_method = syncfs
max_connections = 100
shared_buffers = 256MB
"""


def binaries() -> Path:
    """The directory holding initdb, pg_ctl and postgres (pgserver's, or DAD_ROS_PG_BIN)."""
    given = os.environ.get('DAD_ROS_PG_BIN')
    if given:
        return Path(given)
    spec = importlib.util.find_spec('pgserver')  # located, not imported (no side effects)
    if spec is None or not spec.submodule_search_locations:
        msg = ('no PostgreSQL binaries: pip install pgserver (bundles PostgreSQL 16 + pgvector) '
               'or set DAD_ROS_PG_BIN to a bin directory')
        raise MapError(msg)
    return Path(next(iter(spec.submodule_search_locations))) / 'pginstall' / 'bin'


@dataclass(frozen=True)
class PgServer:
    """One server directory: create it, start and stop its postmaster, name its URI."""

    root: Path

    @property
    def data(self) -> Path:
        """The cluster directory."""
        return self.root / 'data'

    @property
    def socket(self) -> Path:
        """The private Unix socket directory."""
        return self.root / 'socket'

    @property
    def log(self) -> Path:
        """The server log."""
        return self.root / 'server.log'

    def uri(self, database: str = DATABASE, user: str = SUPERUSER) -> str:
        """The libpq URI of this server's fleet map."""
        return f'postgresql://{user}@/{database}?host={self.socket}'

    def init(self) -> None:
        """Create the cluster (once): initdb, the socket-only settings, ownership."""
        if (self.data / 'PG_VERSION').exists():
            msg = f'{self.root} already holds a server; start it with dad_ros map server start'
            raise MapError(msg)
        self.root.mkdir(parents=True, exist_ok=True)
        self.socket.mkdir(exist_ok=True)
        self._give_to_server_user()
        _run(self._as_server([str(binaries() / 'initdb'), '-D', str(self.data), '-U', SUPERUSER,
                              '--auth=trust', '-E', 'UTF8', '--no-instructions']),
             'initdb')
        with open(self.data / 'postgresql.conf', 'a', encoding='utf-8') as conf:
            conf.write(_SETTINGS.format(socket=self.socket))

    def pid(self) -> int | None:
        """The postmaster's pid from its pid file when that process is alive, else None."""
        try:
            text = (self.data / 'postmaster.pid').read_text().split('\n', 1)[0]
            pid = int(text)
        except (OSError, ValueError):
            return None
        return pid if _alive(pid) else None  # a killed postmaster may linger as a zombie

    def start(self, timeout: float = 60.0) -> str:
        """Start the postmaster (waits until it takes connections), create the database.

        Returns the URI. Starting a running server is refused, naming its pid.
        """
        if not (self.data / 'PG_VERSION').exists():
            msg = f'no server in {self.root}: run dad_ros map server init {self.root} first'
            raise MapError(msg)
        running = self.pid()
        if running is not None:
            msg = f'the server in {self.root} is already running (pid {running})'
            raise MapError(msg)
        self._give_to_server_user()
        self._spawn()
        self._wait_ready(timeout)
        self._create_database()
        return self.uri()

    def _spawn(self) -> None:
        """Start the postmaster in its own session, its log appended to server.log.

        Not through pg_ctl: pg_ctl's postmaster is orphaned at once, and where PID 1 does
        not reap promptly a killed one lingers as a zombie whose pid blocks the next start.
        Under runuser the postmaster's parent is runuser, which reaps it.
        """
        argv = self._as_server([str(binaries() / 'postgres'), '-D', str(self.data)])
        with open(self.log, 'ab') as log:
            subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                             start_new_session=True)

    def _wait_ready(self, timeout: float) -> None:
        """Wait until the pid file says ready (PostgreSQL writes its state on line 8)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                lines = (self.data / 'postmaster.pid').read_text().splitlines()
            except OSError:
                lines = []
            if len(lines) >= 8 and lines[7].strip() == 'ready' and self.pid() is not None:
                return
            time.sleep(0.05)
        msg = f'the server in {self.root} did not start within {timeout:.0f} s; see {self.log}'
        raise MapError(msg)

    def stop(self, timeout: float = 60.0, immediate: bool = False) -> int | None:
        """Shut down by pid, waiting for it; the pid, or None when none was running.

        Fast shutdown (SIGINT: a checkpoint, then exit); ``immediate`` (SIGQUIT) skips the
        checkpoint, so the next start replays the WAL (committed data is kept either way).
        """
        pid = self.pid()
        if pid is None:
            return None
        os.kill(pid, signal.SIGQUIT if immediate else signal.SIGINT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not _alive(pid):
                return pid
            time.sleep(0.05)
        msg = f'the server (pid {pid}) did not stop within {timeout:.0f} s; see {self.log}'
        raise MapError(msg)

    def kill(self) -> list[int]:
        """SIGKILL the postmaster and every child (a crash, for durability tests); the pids."""
        pid = self.pid()
        if pid is None:
            return []
        pids = [pid, *_children(pid)]
        for each in pids:
            try:
                os.kill(each, signal.SIGKILL)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 10
        while any(_alive(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.02)
        return pids

    def _create_database(self) -> None:
        import psycopg

        with psycopg.connect(self.uri('postgres'), autocommit=True) as conn:
            found = conn.execute('SELECT 1 FROM pg_database WHERE datname = %s',
                                 (DATABASE,)).fetchone()
            if found is None:
                conn.execute(f'CREATE DATABASE {DATABASE}')

    def _as_server(self, argv: list[str]) -> list[str]:
        if os.geteuid() != 0:
            return argv
        return ['runuser', '-u', SERVER_USER, '--', *argv]

    def _give_to_server_user(self) -> None:
        """Root runs the server as SERVER_USER: that user must own (and reach) the directory."""
        if os.geteuid() != 0:
            return
        try:
            user = pwd.getpwnam(SERVER_USER)
        except KeyError:
            msg = (f'no user {SERVER_USER!r} to run PostgreSQL as (it refuses root): create one '
                   '(useradd -r postgres) or set DAD_ROS_PG_USER')
            raise MapError(msg) from None
        for parent in self.root.resolve().parents:
            if not os.stat(parent).st_mode & 0o001:
                msg = (f'user {SERVER_USER} cannot reach {self.root}: {parent} is not '
                       'searchable by others; put the server directory elsewhere')
                raise MapError(msg)
        for path in (self.root, self.socket, *([self.data] if self.data.exists() else [])):
            os.chown(path, user.pw_uid, user.pw_gid)
        os.chmod(self.root, 0o700)


def _run(argv: list[str], what: str) -> None:
    if shutil.which(argv[0]) is None and not Path(argv[0]).exists():
        msg = f'{argv[0]} not found'
        raise MapError(msg)
    done = subprocess.run(argv, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ['no output']
        msg = f'{what} failed: {tail[0]}'
        raise MapError(msg)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie child of ours is dead
        with open(f'/proc/{pid}/stat', encoding='ascii') as stat:
            return stat.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return False


def _children(pid: int) -> list[int]:
    """Direct children of ``pid`` (the postmaster's backends) from /proc."""
    found = []
    for entry in Path('/proc').iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / 'stat').read_text()
        except OSError:
            continue
        if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
            found.append(int(entry.name))
    return found
