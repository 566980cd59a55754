"""Expected errors: the CLI prints them as one line and exits with code 2, no traceback."""

import errno
import sys


class D2T2Error(Exception):
    """Base class of every error a user can fix (bad input, bad config, unreachable server)."""

    exit_code = 2


class DatasetError(D2T2Error):
    """A dataset that cannot be used: missing, malformed, wrong shapes, NaN, pickled, ..."""


class ConfigError(D2T2Error):
    """A config file or override that does not match its schema."""


class ModelError(D2T2Error):
    """A model bundle that cannot be used: missing files, not a d2t2 bundle, pickled weights."""


class TrackingError(D2T2Error):
    """The MLflow tracking server or registry cannot be reached or refused a request."""


def first_line(err: BaseException) -> str:
    """The first line of an error's message (its type where it has none): what a one-line
    error quotes of an exception from a library."""
    return str(err).splitlines()[0] if str(err) else type(err).__name__


#: What the machine, not the project, refused: errno -> what to tell the user.
MACHINE_ERRORS = {
    errno.EACCES: "permission denied",
    errno.EPERM: "permission denied",
    errno.EROFS: "read-only file system",
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "disk quota exceeded",
}


def machine_error(err: OSError) -> str | None:
    """One line for an OSError the user fixes on the machine (permissions, a full or read-only
    disk); None for any other."""
    what = MACHINE_ERRORS.get(err.errno)
    if what is None:
        return None
    where = f": {err.filename}" if err.filename else ""
    return (
        f"{what}{where}; free space or fix the permissions, or point D2T2_HOME / "
        "MINARI_DATASETS_PATH / MLFLOW_TRACKING_URI somewhere writable"
    )


def run_guarded(call) -> int:
    """Run ``call()`` (a command handler) and return its exit code; expected errors become one
    line on stderr and their exit code (2) - also a full disk or a permission the machine
    refuses -, Ctrl-C 130. Anything else is a bug and keeps its traceback."""
    try:
        return call()
    except D2T2Error as err:
        print(f"d2t2: error: {err}", file=sys.stderr)
        return err.exit_code
    except OSError as err:
        message = machine_error(err)
        if message is None:
            raise
        print(f"d2t2: error: {message}", file=sys.stderr)
        return D2T2Error.exit_code
    except KeyboardInterrupt:
        print("d2t2: interrupted", file=sys.stderr)
        return 130
