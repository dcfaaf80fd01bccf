"""mcube's error type and exit codes.

Every failure a user can cause raises a subclass of :class:`McubeError`; the
CLI prints ``mcube: error: <message>`` on one line and exits with the class's
``exit_code``. Anything else is a bug and exits with 70 (EX_SOFTWARE).
Messages must name the problem and what to do, and must never contain patient
identifiers.
"""
from __future__ import annotations


class McubeError(Exception):
    """Base class: a problem with the user's input or environment."""

    exit_code = 1


class UsageError(McubeError):
    """Bad combination of options or values."""

    exit_code = 2


class InputNotFoundError(McubeError):
    """The input path does not exist or holds nothing readable."""

    exit_code = 3


class InputFormatError(McubeError):
    """The input exists but cannot be read as a volume/mesh (corrupt, unsupported)."""

    exit_code = 4


class GeometryError(McubeError):
    """Slice geometry that cannot be handled (gaps, tilt, mixed orientations...)."""

    exit_code = 5


class EmptyResultError(McubeError):
    """Nothing to extract: iso outside the data range, absent label, empty mask."""

    exit_code = 6


class OutputError(McubeError):
    """The output cannot be written (exists without --overwrite, unwritable folder)."""

    exit_code = 7


class ResourceError(McubeError):
    """Not enough memory (or other resource) for the job."""

    exit_code = 8


class ValidationError(McubeError):
    """The mesh fails print-readiness checks under --strict, or `mcube check` fails."""

    exit_code = 9


class PartialFailure(McubeError):
    """A batch where some cases failed (the rest were written)."""

    exit_code = 10


class Interrupted(McubeError):
    """Ctrl-C or SIGTERM; partial outputs were removed."""

    exit_code = 130


def bug_summary(exc: BaseException) -> str:
    """One identifier-free line for an unexpected exception: ``"ValueError in mcube/io/nifti.py:212"``.

    The exception's own message is left out (except for import errors, which
    name modules): third-party messages can quote raw header values - pydicom
    prints element bytes - and this line goes to stderr and batch manifests.
    ``--debug`` shows the message and the traceback.
    """
    import traceback

    frames = traceback.extract_tb(exc.__traceback__)
    where = ""
    for fr in reversed(frames):
        name = fr.filename.replace("\\", "/")
        if "/mcube/" in name:
            where = f" in mcube/{name.rsplit('/mcube/', 1)[1]}:{fr.lineno}"
            break
    if not where and frames:
        where = f" in {frames[-1].filename.replace(chr(92), '/').rsplit('/', 1)[-1]}:{frames[-1].lineno}"
    detail = f" ({str(exc).splitlines()[0][:160]})" if isinstance(exc, ImportError) and str(exc) else ""
    return f"{type(exc).__name__}{where}{detail}"


EXIT_CODES = {
    0: "success",
    1: "other mcube error",
    2: "usage: bad options or values",
    3: "input not found / nothing readable",
    4: "input unreadable or unsupported",
    5: "slice geometry cannot be handled",
    6: "nothing to extract (iso outside range, absent label, empty mask)",
    7: "output cannot be written",
    8: "not enough memory",
    9: "mesh not print-ready (check, --strict)",
    10: "batch finished with some failed cases",
    70: "internal error (a bug: please report with --debug output)",
    130: "interrupted (Ctrl-C / SIGTERM)",
}
