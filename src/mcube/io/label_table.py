"""Label tables: which value is which structure, what it is called, its colour.

A :class:`LabelTable` maps integer label values to names and RGB colours, and
says where they came from (``source``). Tables come from

* a file the user gives (:func:`load_label_table`: TOML, JSON, CSV/TSV,
  ITK-SNAP label descriptions, 3D Slicer colour tables, FreeSurfer LUTs);
* the input itself: the CIFTI/Caret XML label table that TotalSegmentator
  writes into its NIfTI files as a header extension
  (:func:`parse_caret_label_table`), a 3D Slicer ``.seg.nrrd``'s segment
  metadata, DICOM SEG segment labels, RTSTRUCT ROI names (their readers);
* a file beside the input with the same stem (:func:`sidecar_table`);
* a table shipped with mcube (:func:`builtin_table`, TotalSegmentator's).
"""
from __future__ import annotations

import colorsys
import csv
import io
import json
import re
import shlex
import tomllib
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from ..errors import InputFormatError, InputNotFoundError, UsageError

RGB = tuple[int, int, int]

#: Built-in tables: name -> file in ``configs/``.
BUILTIN_TABLES = {
    "totalsegmentator": "totalsegmentator_v2_total.csv",
    "totalsegmentator_v2_total": "totalsegmentator_v2_total.csv",
}

# Twenty well-separated colours for the first labels (value 1 gets the first);
# later values get golden-angle hues so neighbouring ids still differ.
_PALETTE: tuple[RGB, ...] = (
    (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
    (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212),
    (0, 128, 128), (220, 190, 255), (170, 110, 40), (255, 250, 200), (128, 0, 0),
    (170, 255, 195), (128, 128, 0), (255, 215, 180), (0, 0, 128), (128, 128, 128),
)


def default_color(label: int) -> RGB:
    """A deterministic, well-spread display colour for a label value.

    Parameters
    ----------
    label : int
        Label value (1 and up; 0 is background and gets grey).

    Returns
    -------
    tuple of int
        RGB, 0-255.
    """
    label = int(label)
    if label <= 0:
        return (128, 128, 128)
    if label <= len(_PALETTE):
        return _PALETTE[label - 1]
    hue = (label * 0.618033988749895) % 1.0
    # Alternate saturation/value so hues that come round again stay distinct.
    sat = (0.55, 0.75, 0.95)[label % 3]
    val = (0.95, 0.75, 0.85)[(label // 3) % 3]
    r, g, b = colorsys.hsv_to_rgb(hue, sat, val)
    return (round(r * 255), round(g * 255), round(b * 255))


def _normalise(name: str) -> str:
    """Key for forgiving name lookup: case, spaces, '-' and '_' do not matter."""
    return re.sub(r"[\s_\-]+", "_", unicodedata.normalize("NFKC", name).strip().casefold())


@dataclass
class LabelTable:
    """Label value -> name and colour.

    Parameters
    ----------
    names : dict[int, str]
        Structure name of each label value.
    colors : dict[int, tuple[int, int, int]]
        RGB 0-255 of label values that have one; others use
        :func:`default_color`.
    source : str, optional
        Where the table came from (for messages).
    """

    names: dict[int, str] = field(default_factory=dict)
    colors: dict[int, RGB] = field(default_factory=dict)
    source: str | None = None

    def __post_init__(self) -> None:
        self.names = {int(k): str(v) for k, v in self.names.items()}
        self.colors = {int(k): _rgb(v) for k, v in self.colors.items()}

    def __len__(self) -> int:
        return len(self.names)

    def __contains__(self, label: object) -> bool:
        return label in self.names

    @property
    def ids(self) -> list[int]:
        return sorted(self.names)

    def name(self, label: int) -> str:
        """Name of ``label``, or ``label_<value>`` when the table has none."""
        return self.names.get(int(label), f"label_{int(label)}")

    def color(self, label: int) -> RGB:
        """Colour of ``label``, or the default palette colour."""
        return self.colors.get(int(label), default_color(label))

    def id_for(self, name: str) -> int | None:
        """Label value called ``name`` (case-insensitive), or None.

        An exact case-insensitive match wins; otherwise spaces, ``-`` and
        ``_`` are treated alike ("Lt Lung" finds "lt_lung").
        """
        folded = name.strip().casefold()
        for k in sorted(self.names):
            if self.names[k].strip().casefold() == folded:
                return k
        key = _normalise(name)
        for k in sorted(self.names):
            if _normalise(self.names[k]) == key:
                return k
        return None

    def merged(self, other: "LabelTable | None") -> "LabelTable":
        """A new table: this one with ``other``'s entries laid over it."""
        if other is None:
            return LabelTable(dict(self.names), dict(self.colors), self.source)
        names = {**self.names, **other.names}
        colors = {**self.colors, **other.colors}
        return LabelTable(names, colors, other.source or self.source)

    @classmethod
    def from_names(cls, names: Mapping[int, str], colors: Mapping[int, RGB] | None = None, source: str | None = None) -> "LabelTable":
        """A table from plain ``{value: name}`` (and optional ``{value: rgb}``) mappings."""
        return cls(dict(names), dict(colors or {}), source)

    @classmethod
    def from_volume(cls, volume) -> "LabelTable":
        """The names and colours a loader found in the input itself."""
        return cls(dict(volume.label_names), dict(volume.label_colors), "input")


def _rgb(value) -> RGB:
    if isinstance(value, str):
        text = value.strip().lstrip("#")
        if not re.fullmatch(r"[0-9a-fA-F]{6}", text):
            raise ValueError(f"not a colour: {value!r}")
        return (int(text[0:2], 16), int(text[2:4], 16), int(text[4:6], 16))
    vals = [float(v) for v in value][:3]
    if len(vals) != 3:
        raise ValueError(f"a colour needs 3 components, got {value!r}")
    if all(0.0 <= v <= 1.0 for v in vals) and any(0.0 < v < 1.0 for v in vals):
        # 0-1 floats (Slicer/matplotlib style), not 0-255 integers.
        vals = [v * 255.0 for v in vals]
    if not all(0.0 <= v <= 255.0 for v in vals):
        raise ValueError(f"colour components must be 0-255, got {value!r}")
    return tuple(int(round(v)) for v in vals)  # type: ignore[return-value]


# ----------------------------------------------------------------- file readers
def load_label_table(path: str | Path) -> LabelTable:
    """Read a label table file.

    Parameters
    ----------
    path : path
        One of

        * ``.toml`` / ``.json``: ``{"1": "liver"}``, ``{"1": {"name": ...,
          "color": [r, g, b]}}``, either at top level or under ``labels``;
          or a list of ``{"id"/"value"/"label": n, "name": ..., "color": ...}``.
          Colours may be ``[r, g, b]`` (0-255 or 0-1) or ``"#rrggbb"``.
        * ``.csv`` / ``.tsv``: rows ``id,name[,r,g,b[,a]]``; an optional header
          may name the columns (``id``/``value``/``label``/``labelvalue``,
          ``name``, ``r``/``g``/``b`` or ``color_r``..., or ``color``).
        * ITK-SNAP label descriptions (``.txt``/``.label``): ``IDX R G B A VIS
          MSH "LABEL"``.
        * 3D Slicer colour tables (``.ctbl``/``.txt``): ``id name r g b a``.

        ``#`` starts a comment line in the text formats.

    Returns
    -------
    LabelTable
        Background (value 0) is dropped: it is never a structure.

    Raises
    ------
    InputNotFoundError
        The file does not exist.
    InputFormatError
        The file cannot be parsed; the message names the line.
    """
    path = Path(path)
    if not path.is_file():
        raise InputNotFoundError(f"label table {path} not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        text = path.read_text(encoding="latin-1")
    except OSError as exc:
        raise InputNotFoundError(f"cannot read label table {path}: {exc.strerror or exc}") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as exc:
                raise ValueError(str(exc)) from None
            names, colors = _from_mapping(data)
        elif suffix == ".json":
            try:
                data = json.loads(text)
            except json.JSONDecodeError as exc:
                raise ValueError(f"invalid JSON ({exc.msg}, line {exc.lineno})") from None
            names, colors = _from_mapping(data)
        elif suffix in (".csv", ".tsv"):
            names, colors = _from_csv(text, delimiter="\t" if suffix == ".tsv" else None)
        elif _first_data_line(text).count(",") >= 1 and '"' not in _first_data_line(text):
            names, colors = _from_csv(text, delimiter=",")  # a .txt that is really CSV
        else:
            names, colors = _from_text_table(text)
    except ValueError as exc:
        raise InputFormatError(f"cannot read label table {path}: {exc}") from None
    names.pop(0, None)
    colors.pop(0, None)
    if not names:
        raise InputFormatError(f"label table {path} defines no labels")
    return LabelTable(names, {k: v for k, v in colors.items() if k in names}, f"--label-table {path.name}")


def _first_data_line(text: str) -> str:
    return next((ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")


def _as_id(value, where: str) -> int:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: label value {value!r} is not a number") from None
    if not f.is_integer() or f < 0:
        raise ValueError(f"{where}: label value {value!r} is not a non-negative integer")
    return int(f)


def _from_mapping(data) -> tuple[dict[int, str], dict[int, RGB]]:
    if isinstance(data, Mapping) and "labels" in data:
        data = data["labels"]
    names: dict[int, str] = {}
    colors: dict[int, RGB] = {}

    def add(key, entry, where):
        if isinstance(entry, str):
            names[_as_id(key, where)] = entry
            return
        if not isinstance(entry, Mapping):
            raise ValueError(f"{where}: expected a name or a table, got {type(entry).__name__}")
        label_field = entry.get("label")
        label_is_name = isinstance(label_field, str) and not label_field.strip().isdigit()
        if key is None:
            for k in ("id", "value", "index", "label"):
                if entry.get(k) is not None and not (k == "label" and label_is_name):
                    key = entry[k]
                    break
            else:
                raise ValueError(f"{where}: entry has no id/value")
        label = _as_id(key, where)
        name = entry.get("name", label_field if label_is_name else None)
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"{where}: label {label} has no name")
        names[label] = name
        col = entry.get("color", entry.get("colour", entry.get("rgb")))
        if col is not None:
            try:
                colors[label] = _rgb(col)
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None

    if isinstance(data, Mapping):
        keys = list(data)
        if keys and all(isinstance(v, int) and not isinstance(v, bool) for v in data.values()) and not any(
            str(k).strip().isdigit() for k in keys
        ):
            # name -> id form, e.g. {"liver": 5}
            for k, v in data.items():
                names[_as_id(v, f"entry {k!r}")] = str(k)
            return names, colors
        for k, v in data.items():
            add(k, v, f"entry {k!r}")
    elif isinstance(data, list):
        for n, v in enumerate(data, 1):
            add(None, v, f"entry {n}")
    else:
        raise ValueError("expected a table of labels")
    return names, colors


_ID_HEADERS = ("id", "value", "labelvalue", "label_value", "index", "idx", "label")
_NAME_HEADERS = ("name", "labelname", "label_name", "structure", "description")


def _from_csv(text: str, delimiter: str | None) -> tuple[dict[int, str], dict[int, RGB]]:
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        return {}, {}
    if delimiter is None:
        try:
            delimiter = csv.Sniffer().sniff(lines[0], delimiters=",;\t").delimiter
        except csv.Error:
            delimiter = ","
    rows = list(csv.reader(io.StringIO("\n".join(lines)), delimiter=delimiter))
    header = [h.strip().casefold().replace(" ", "_") for h in rows[0]]
    id_col, name_col, rgb_cols, color_col = 0, 1, (2, 3, 4), None
    has_header = not header[0].lstrip("-").replace(".", "", 1).isdigit()
    if has_header:
        rows = rows[1:]
        # "label" is a value in some tables ("label,name") and a name in
        # others ("value,label"): prefer the unambiguous headers.
        ids = [i for h in _ID_HEADERS if h != "label" for i, x in enumerate(header) if x == h]
        names = [i for h in _NAME_HEADERS for i, x in enumerate(header) if x == h]
        labels = [i for i, x in enumerate(header) if x == "label"]
        id_col = next(iter(ids or [i for i in labels if i not in names]), None)
        name_col = next(iter([i for i in names + labels if i != id_col]), None)
        if id_col is None or name_col is None:
            raise ValueError(f"header {','.join(header)!r} lacks an id and a name column")
        cols = {h: i for i, h in enumerate(header)}
        rgb = [next((cols[c] for c in (f"{x}", f"color_{x}", f"colour_{x}") if c in cols), None) for x in "rgb"]
        rgb_cols = tuple(rgb) if None not in rgb else None
        color_col = cols.get("color", cols.get("colour"))
    names: dict[int, str] = {}
    colors: dict[int, RGB] = {}
    for n, row in enumerate(rows, 2 if has_header else 1):
        row = [c.strip() for c in row]
        if not any(row):
            continue
        where = f"row {n}"
        if len(row) <= max(id_col, name_col):
            raise ValueError(f"{where}: expected at least an id and a name")
        label = _as_id(row[id_col], where)
        names[label] = row[name_col]
        try:
            if rgb_cols and len(row) > max(rgb_cols) and all(row[c] for c in rgb_cols):
                colors[label] = _rgb([row[c] for c in rgb_cols])
            elif color_col is not None and len(row) > color_col and row[color_col]:
                colors[label] = _rgb(row[color_col])
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    return names, colors


def _from_text_table(text: str) -> tuple[dict[int, str], dict[int, RGB]]:
    """ITK-SNAP label descriptions or a Slicer colour table (whitespace separated)."""
    names: dict[int, str] = {}
    colors: dict[int, RGB] = {}
    for n, line in enumerate(text.splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        where = f"line {n}"
        try:
            parts = shlex.split(stripped, posix=True)
        except ValueError:
            raise ValueError(f"{where}: unbalanced quotes") from None
        if '"' in stripped and len(parts) >= 8:
            # ITK-SNAP: IDX -R- -G- -B- -A-- VIS MSH "LABEL"
            label = _as_id(parts[0], where)
            names[label] = parts[7]
            colors[label] = _rgb_strict(parts[1:4], where)
        elif len(parts) >= 5:
            # Slicer: id name r g b [a]; names have no spaces (Slicer writes
            # underscores), so a longer line is a name with spaces only if the
            # last 3 or 4 fields are the colour.
            label = _as_id(parts[0], where)
            tail = 4 if len(parts) >= 6 and _all_numbers(parts[-4:]) else 3
            if not _all_numbers(parts[-tail:]):
                raise ValueError(f"{where}: expected 'id name r g b a'")
            names[label] = " ".join(parts[1 : len(parts) - tail])
            colors[label] = _rgb_strict(parts[len(parts) - tail : len(parts) - tail + 3], where)
        elif len(parts) >= 2:
            label = _as_id(parts[0], where)
            names[label] = " ".join(parts[1:])
        else:
            raise ValueError(f"{where}: expected 'id name r g b a'")
        if not names[label]:
            raise ValueError(f"{where}: label {label} has no name")
    return names, colors


def _all_numbers(parts: Sequence[str]) -> bool:
    try:
        [float(p) for p in parts]
    except ValueError:
        return False
    return True


def _rgb_strict(parts: Sequence[str], where: str) -> RGB:
    try:
        vals = [int(round(float(p))) for p in parts]
    except ValueError:
        raise ValueError(f"{where}: colour {' '.join(parts)!r} is not numeric") from None
    if not all(0 <= v <= 255 for v in vals):
        raise ValueError(f"{where}: colour components must be 0-255")
    return tuple(vals)  # type: ignore[return-value]


def _configs_dir() -> Path:
    """The configs folder: installed package data, or the repository's configs/."""
    try:
        from importlib import resources

        entry = resources.files("mcube.configs")
        candidate = Path(str(entry))
        if candidate.is_dir():
            return candidate
    except (ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parents[2] / "configs"


def builtin_table(name: str) -> LabelTable:
    """A label table shipped with mcube.

    Parameters
    ----------
    name : str
        ``"totalsegmentator"`` (TotalSegmentator v2 task "total", ids 1-117).

    Raises
    ------
    UsageError
        Unknown table name.
    """
    key = name.strip().casefold()
    if key not in BUILTIN_TABLES:
        raise UsageError(f"unknown built-in label table {name!r}; available: {', '.join(sorted(BUILTIN_TABLES))}")
    table = load_label_table(_configs_dir() / BUILTIN_TABLES[key])
    table.source = f"the built-in {key} table"
    return table




# ----------------------------------------------------------------- tables inside and beside inputs
def parse_caret_label_table(content: bytes | str) -> LabelTable | None:
    """The label table of a CIFTI/Caret XML NIfTI extension, or None if it holds none.

    TotalSegmentator writes ``<CaretExtension> ... <LabelTable><Label Key="1"
    Red="0.0" Green="1.0" Blue="0.0" Alpha="1"><![CDATA[spleen]]></Label>``
    into every label map it saves (extension code 0); CIFTI-2 files use the
    same ``<LabelTable>`` element (code 32). Colours are 0-1 floats.
    """
    import xml.etree.ElementTree as ET

    text = content.decode("utf-8", "replace") if isinstance(content, bytes) else content
    if "<LabelTable" not in text:
        return None
    try:
        root = ET.fromstring(text.strip().rstrip("\x00"))
    except ET.ParseError:
        return None
    names: dict[int, str] = {}
    colors: dict[int, RGB] = {}
    for label in root.iter("Label"):
        try:
            key = int(label.get("Key", ""))
        except ValueError:
            continue
        name = (label.text or "").strip()
        if key == 0 or not name:
            continue
        names[key] = name
        try:
            rgb = [float(label.get(c, "")) for c in ("Red", "Green", "Blue")]
            colors[key] = tuple(int(round(min(max(v, 0.0), 1.0) * 255)) for v in rgb)  # type: ignore[assignment]
        except ValueError:
            pass
    return LabelTable(names, colors, "the file's label-table extension (CIFTI/Caret XML)") if names else None


#: Label tables looked for beside an input with the same stem, in this order.
SIDECAR_SUFFIXES = (".txt", ".lut", ".ctbl", ".csv", ".tsv", ".json")


def sidecar_table(input_path: str | Path, stem: str) -> tuple[LabelTable | None, str | None]:
    """A label table beside ``input_path`` named ``<stem>.txt`` (FreeSurfer/ITK-SNAP LUT), ``.lut``,
    ``.ctbl`` (3D Slicer), ``.csv``, ``.tsv`` or ``.json``.

    Returns ``(table, warning)``: the first such file that parses, or None;
    a file with the right name that is not a label table gives a warning
    (a README.txt is not an error).
    """
    folder = Path(input_path).parent
    for suffix in SIDECAR_SUFFIXES:
        candidate = folder / f"{stem}{suffix}"
        if not candidate.is_file():
            continue
        try:
            table = load_label_table(candidate)
        except (InputFormatError, InputNotFoundError) as exc:
            return None, f"ignored {candidate.name} beside the input: not a label table ({exc})"
        table.source = f"{candidate.name} beside the input"
        return table, None
    return None, None
