"""Which labels to mesh and what to call them.

* :func:`resolve_labels` turns a user's ``--labels`` value ("all", "1,5,7",
  "liver,spleen", "10-14") into the label values to extract.
* :func:`names_for` decides where a label map's names and colours come from,
  in this order: ``--label-table`` (a file, or ``totalsegmentator`` for the
  built-in table); the input itself (its readers put what the file says in
  ``Volume.label_names``: NIfTI Caret/CIFTI label-table extension, 3D Slicer
  segment metadata, DICOM SEG segment labels, RTSTRUCT ROI names); a table
  beside the input with the same stem (the loader attaches it); otherwise
  ``label_<id>``. A structure is never named from a guess.
* :func:`safe_filename` turns structure names into per-label file names.
"""
from __future__ import annotations

import difflib
import re
import unicodedata
from typing import Iterable, Sequence

from .errors import EmptyResultError, UsageError
from .io.common import present_labels
from .io.label_table import BUILTIN_TABLES, LabelTable, builtin_table, load_label_table
from .model import Volume

__all__ = ["names_for", "resolve_labels", "safe_filename", "present_labels", "LabelTable"]


def user_table(spec: str | None) -> LabelTable | None:
    """The table ``--label-table`` names: a built-in one by name, else a file."""
    if not spec:
        return None
    if str(spec).strip().casefold() in BUILTIN_TABLES:
        return builtin_table(str(spec))
    return load_label_table(spec)


def names_for(volume: Volume, spec: str | None = None) -> LabelTable:
    """The label table a label map's structures are named from (see the module docstring).

    The result's ``source`` says where the names came from (for the report
    and ``mcube info``); ids without a name get ``label_<id>``.
    """
    table = user_table(spec)
    own = LabelTable(dict(volume.label_names), dict(volume.label_colors),
                     volume.meta.get("label_source") or ("input" if volume.label_names else None))
    if table is None:
        return own
    # The user's table wins; the file's own colours stay where the user's table has none.
    merged = own.merged(table)
    merged.source = table.source
    return merged


def _trimmed(names: Sequence[str], limit: int = 25) -> str:
    shown = ", ".join(names[:limit])
    if len(names) > limit:
        shown += f", ... ({len(names) - limit} more)"
    return shown


def resolve_labels(spec: str | Sequence | None, present_ids: Iterable[int], table: LabelTable | None = None) -> list[int]:
    """The label values a ``--labels`` value asks for.

    Parameters
    ----------
    spec : str, sequence or None
        ``None``, ``""`` or ``"all"``: every non-zero label present.
        Otherwise comma-separated items, each a value (``5``), an inclusive
        range (``10-14``) or a name from ``table`` (case-insensitive; spaces,
        ``-`` and ``_`` are interchangeable). A sequence of such items is
        accepted too.
    present_ids : iterable of int
        Label values that occur in the data (see :func:`present_labels`).
    table : LabelTable, optional
        Names for name lookup.

    Returns
    -------
    list of int
        In the order asked, without repeats ("all": ascending).

    Raises
    ------
    UsageError
        Malformed item, background (0) asked for, or a name the table does not
        know (the message lists the valid names, trimmed when long).
    EmptyResultError
        Nothing present, or asked-for labels that are not present (named).
    """
    present = sorted({int(v) for v in present_ids} - {0})
    table = table or LabelTable()
    if spec is None or (isinstance(spec, str) and spec.strip().casefold() in ("", "all")):
        if not present:
            raise EmptyResultError("the label map holds no non-zero labels; nothing to extract")
        return present
    items = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s).strip() for s in spec]
    items = [s for s in items if s]
    if not items:
        raise UsageError("--labels is empty; give 'all', values such as 1,5,7 or names such as liver,spleen")
    wanted: list[int] = []
    unknown: list[str] = []
    for item in items:
        if re.fullmatch(r"\d+", item):
            ids = [int(item)]
        elif m := re.fullmatch(r"(\d+)\s*-\s*(\d+)", item):
            lo, hi = int(m.group(1)), int(m.group(2))
            if lo > hi:
                raise UsageError(f"label range {item!r} runs backwards; write {hi}-{lo}")
            ids = list(range(lo, hi + 1))
            if hi - lo > 100000:
                raise UsageError(f"label range {item!r} is too large")
            # A range asks for what is there; only an all-absent range is an error.
            in_range = [i for i in ids if i in present]
            ids = in_range or ids
        elif re.fullmatch(r"-\d+", item):
            raise UsageError(f"label {item} is negative; label values are 1 and up")
        else:
            label = table.id_for(item)
            if label is None:
                unknown.append(item)
                continue
            ids = [label]
        for i in ids:
            if i == 0:
                raise UsageError("label 0 is background and cannot be extracted; ask for labels 1 and up")
            if i not in wanted:
                wanted.append(i)
    if unknown:
        valid = [table.names[k] for k in table.ids]
        if not valid:
            raise UsageError(
                f"unknown label name(s) {', '.join(map(repr, unknown))}: this input has no label names; "
                "use label values (e.g. 1,5) or give a label table with --label-table"
            )
        hints = []
        for u in unknown:
            close = difflib.get_close_matches(u.casefold(), [v.casefold() for v in valid], n=1, cutoff=0.75)
            if close:
                hints.append(f"{u!r}: did you mean {next(v for v in valid if v.casefold() == close[0])!r}?")
        hint = f" ({'; '.join(hints)})" if hints else ""
        raise UsageError(
            f"unknown label name(s) {', '.join(map(repr, unknown))}{hint}; valid names: {_trimmed(valid)}"
        )
    missing = [i for i in wanted if i not in present]
    if missing:
        named = ", ".join(f"{i} ({table.names[i]})" if i in table.names else str(i) for i in missing)
        if not present:
            raise EmptyResultError(f"label(s) {named} not present: the label map holds no non-zero labels")
        shown = _trimmed([str(p) for p in present])
        raise EmptyResultError(f"label(s) {named} not present in the input; present labels: {shown}")
    return wanted


# ----------------------------------------------------------------- file names
_WINDOWS_RESERVED = {"CON", "PRN", "AUX", "NUL", "CONIN$", "CONOUT$"} | {
    f"{d}{n}" for d in ("COM", "LPT") for n in list("123456789") + ["¹", "²", "³"]
}


def safe_filename(name: str, taken: set[str] | None = None, *, max_length: int = 100, fallback: str = "label") -> str:
    """A portable file-name stem for a structure name.

    Path separators, control characters and characters Windows forbids
    (``<>:"/\\|?*``) become ``_``; whitespace runs become ``_``; leading dots
    and dashes (hidden files, option look-alikes) and trailing dots/spaces are
    removed; Windows device names (CON, NUL, COM1, ...) get a ``_`` suffix.

    Parameters
    ----------
    name : str
        Structure name (may be anything a DICOM file holds).
    taken : set of str, optional
        Stems already used; the result is made unique against them
        case-insensitively (``liver``, ``liver_2``, ...) and added to the set.
    max_length : int
        Longest stem returned (before a uniqueness suffix is appended, the stem
        is shortened so the total stays within this length).
    fallback : str
        Used when nothing printable is left.

    Returns
    -------
    str
        A stem without extension.
    """
    text = unicodedata.normalize("NFC", str(name))
    text = "".join("_" if (unicodedata.category(c)[0] == "C" or c in '<>:"/\\|?*') else c for c in text)
    text = re.sub(r"\s+", "_", text.strip())
    text = re.sub(r"_+", "_", text)
    text = text.lstrip(".-_").rstrip(". _")
    if not text:
        text = fallback
    text = text[:max_length].rstrip(". _") or fallback
    stem, dot, rest = text.partition(".")
    if stem.upper() in _WINDOWS_RESERVED:
        # "CON" and "CON.anything" are devices on Windows; "CON_" is a file.
        text = f"{stem}_{dot}{rest}"
    if taken is None:
        return text
    folded = {t.casefold() for t in taken}
    candidate, n = text, 1
    while candidate.casefold() in folded:
        n += 1
        suffix = f"_{n}"
        candidate = text[: max_length - len(suffix)].rstrip(". _") + suffix
    taken.add(candidate)
    return candidate


