"""``--storage``: a journal file (``*.log``) or a database URL, opened with errors that say what to do."""

from __future__ import annotations

import time
from pathlib import Path

import sqlalchemy
from optuna.storages import BaseStorage, InMemoryStorage, JournalStorage, RDBStorage
from optuna.storages.journal import JournalFileBackend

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
      ``sqlite:///study.db``, ``mysql+pymysql://...``), opened as an :class:`RDBStorage`.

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
            return RDBStorage(url)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            time.sleep(0.2 * (attempt + 1))
    return RDBStorage(url)
