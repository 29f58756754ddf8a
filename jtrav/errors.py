"""Errors that mean "the input is wrong", not "the code is wrong".

`launch.py` prints these as one line, `launch.py JOB: message`, and exits non-zero; everything else
keeps its traceback, so a genuine bug never hides behind a one-liner. `JTRAV_DEBUG=1` shows the
traceback of these too. A job converts bad input into one of these at its boundary (flags checked
before any work starts) rather than letting a ValueError escape from deep inside the library.

`UsageError` (exit status 2) is a wrong flag, value or config key; `DataError` (exit status 1) a
file that is wrong. `read_json` is the project's one reader of a JSON file, a DataError naming the
file when it is missing or is not JSON.
"""

import json
import pathlib


class UsageError(ValueError):
    """A flag, a value or a named path on the command line is wrong (launch.py exits 2). A
    ValueError, as a wrong value is, so library callers that catch ValueError still do."""


class ConfigError(UsageError, ValueError):
    """A config file or a `--config.KEY=VALUE` override is wrong (message: the key, the value, the type)."""


class ConfigKeyError(ConfigError, KeyError):
    """An override names a key the config does not have."""

    __str__ = Exception.__str__  # KeyError's own str() would wrap the message in quotes


class ConfigFileError(ConfigError, FileNotFoundError):
    """The config file named by --config does not exist."""


class DataError(ValueError):
    """A problem with a file of a dataset or a run (launch.py exits 1); the message names the file
    and the field."""


class MissingFileError(DataError, FileNotFoundError):
    """A file a dataset or a run must have is not there (a DataError, exit 1; a FileNotFoundError for
    library callers that catch that)."""


def read_json(path, what="file"):
    """The parsed JSON of `path`; DataError naming the file (and `what` it is) when it is missing,
    unreadable or not valid JSON."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DataError(f"{path}: missing {what}")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: not valid JSON ({e})") from None


def existing_dir(flag: str, value) -> pathlib.Path:
    """The folder a flag names, or UsageError saying that it is missing."""
    path = pathlib.Path(value)
    if not path.is_dir():
        raise UsageError(f"{flag} {value}: {'not a folder' if path.exists() else 'no such folder'}")
    return path


def existing_path(flag: str, value) -> pathlib.Path:
    """The file or folder a flag names, or UsageError saying that it is missing."""
    path = pathlib.Path(value)
    if not path.exists():
        raise UsageError(f"{flag} {value}: no such file or folder")
    return path
