"""``--storage``: a journal file (``*.log``) or a database URL, opened with errors that say what to do."""

from __future__ import annotations

import os
import socket
import time
import warnings
from pathlib import Path

import optuna
import sqlalchemy
from optuna.storages import BaseStorage, InMemoryStorage, JournalStorage, RDBStorage
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState

HEARTBEAT_INTERVAL = 60
"""Seconds between the heartbeats a trial's worker writes to a database storage."""
GRACE_PERIOD = 300
"""Seconds without a heartbeat after which a database storage's running trial is stale (its worker is gone)."""

# The pip package of each SQLAlchemy driver (postgresql:// means psycopg 3 from SQLAlchemy 2.1 on, psycopg2 before).
_DRIVERS = {
    "psycopg": "'psycopg[binary]'",
    "psycopg2": "psycopg2-binary",
    "mysqldb": "mysqlclient",
    "pymysql": "PyMySQL",
}


class StorageError(ValueError):
    """A ``--storage`` that cannot be opened; the message says why and how to fix it."""


def open_storage(text: str) -> BaseStorage:
    """The Optuna storage that ``text`` names.

    - a path ending in ``.log``: a :class:`JournalStorage` on a :class:`JournalFileBackend` (several processes on
      one machine, or on machines sharing a file system with working file locks, can share it);
    - anything else is a SQLAlchemy database URL (``postgresql://user:password@host:5432/db``,
      ``sqlite:///study.db``, ``mysql+pymysql://...``), opened as an :class:`RDBStorage` with a heartbeat, so that
      the trial of a worker that was killed is failed (:func:`fail_stale_trials`).

    :raises StorageError: the text is neither, the URL's dialect or driver is unknown or not installed, or the
        database cannot be reached.
    """
    text = text.strip()
    if text.endswith(".log"):
        path = Path(text).expanduser()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            return JournalStorage(JournalFileBackend(str(path)))
        except OSError as error:
            raise StorageError(f"--storage {text!r}: cannot write the journal file ({error})") from error
    hint = (
        "Give a journal file path ending in .log (e.g. runs/tune/study.log), or a database URL such as "
        "postgresql://user:password@host:5432/optuna or sqlite:///study.db."
    )
    try:
        url = sqlalchemy.engine.make_url(text)
    except sqlalchemy.exc.ArgumentError as error:
        raise StorageError(f"--storage {text!r} is neither a journal file nor a database URL. {hint}") from error
    shown = url.render_as_string(hide_password=True)
    try:
        driver = url.get_dialect().driver
    except sqlalchemy.exc.NoSuchModuleError as error:
        raise StorageError(f"--storage {shown!r}: unknown database dialect {url.drivername!r}. {hint}") from error
    try:
        return _rdb_storage(text)
    except ImportError as error:  # the driver is imported when the engine is created
        package = _DRIVERS.get(driver, "the database's Python driver")
        raise StorageError(
            f"--storage {shown!r}: the {driver} driver is not installed ({error.__cause__ or error}); "
            f"pip install {package}"
        ) from error
    except sqlalchemy.exc.SQLAlchemyError as error:
        reason = str(getattr(error, "orig", None) or error).strip().splitlines()[0]
        raise StorageError(f"--storage {shown!r}: cannot open the database: {reason}") from error


def storage_label(storage: BaseStorage | str | None) -> str:
    """How to name a storage in messages and in the optuna-dashboard command (passwords hidden)."""
    if isinstance(storage, JournalStorage):
        backend = storage._backend  # Optuna keeps the backend private; its path is what the dashboard takes
        return str(getattr(backend, "_file_path", "journal"))
    if isinstance(storage, RDBStorage):
        return sqlalchemy.engine.make_url(storage.url).render_as_string(hide_password=True)
    if storage is None or isinstance(storage, InMemoryStorage):
        return "in memory"
    return str(storage)


def _rdb_storage(url: str, attempts: int = 5) -> RDBStorage:
    """An RDBStorage; retried while another worker creates Optuna's tables in the same fresh database.

    Workers started together on an empty database all create the schema at once; PostgreSQL lets one win and
    fails the others on its catalog's unique keys (IntegrityError or ProgrammingError). The tables are there then.
    """
    for attempt in range(attempts - 1):
        try:
            return _heartbeat_storage(url)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            time.sleep(0.2 * (attempt + 1))
    return _heartbeat_storage(url)


def _heartbeat_storage(url: str) -> RDBStorage:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # the heartbeat's arguments
        return RDBStorage(url, heartbeat_interval=HEARTBEAT_INTERVAL, grace_period=GRACE_PERIOD)


def worker_name() -> str:
    """``host:pid`` of this process: a trial's ``worker`` attribute."""
    return f"{socket.gethostname()}:{os.getpid()}"


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: nothing is sent, only whether the process exists is checked
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def fail_stale_trials(study: optuna.Study, storage: BaseStorage) -> list[int]:
    """Fail the study's running trials whose worker is gone (a killed process); returns their numbers.

    A database storage has a heartbeat: Optuna's :func:`optuna.storages.fail_stale_trials` fails the trials whose
    heartbeat stopped ``GRACE_PERIOD`` seconds ago (Optuna also does so before each new trial). A journal file has
    none: a running trial whose ``worker`` (``host:pid``) is a process of this host that no longer exists is
    failed; running trials of other hosts are left as they are, since their process cannot be looked at from here.
    The latter's ``fail_reason`` says so.
    """
    before = {trial.number for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)  # nothing where the storage has no heartbeat
    host, failed = socket.gethostname(), []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.FAIL)):
        if trial.number not in before:
            continue
        if trial.state == TrialState.FAIL:  # by the heartbeat (a finished trial takes no fail_reason)
            failed.append(trial.number)
            continue
        worker = str(trial.user_attrs.get("worker", ""))
        name, _, pid = worker.rpartition(":")
        if name != host or not pid.isdigit() or _process_exists(int(pid)):
            continue
        try:
            storage.set_trial_user_attr(trial._trial_id, "fail_reason", f"stale: its worker {worker} is gone")
            storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL)
        except optuna.exceptions.UpdateFinishedTrialError:  # it finished, or another worker failed it, meanwhile
            continue
        failed.append(trial.number)
    return failed
