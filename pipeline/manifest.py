"""The batch manifest (docs/batch.md): which sessions `batch` runs, with their inputs and settings.

A JSON or YAML file ``{"defaults": {...}, "sessions": [{...}, ...]}`` (a bare list is the sessions),
or a CSV with one row per session. Each session entry:

| key | meaning | default |
|---|---|---|
| session | the session folder | (required) |
| name | its name in the summary | the folder's name |
| reference | reference mesh of the object | SESSION/reference/object.ply |
| parts | ``NAME:CLASS[:key=value...]`` specs, as `run --part` | one per GAPart link of SESSION/reference/link_annotation_gapartnet.json |
| picks | point picks for `gt object` | none |
| checkpoint | SAFAG checkpoint | the bundled one |
| predictions | prediction files eval scores beside the model | none |
| config | {stage: {setting: value}} for recon, object, part, labels, eval | defaults' |

``defaults`` holds any of these keys but session and name. Paths are relative to the manifest's
folder, paths inside a part spec relative to the session. CSV: the same keys as columns; parts and
predictions separated by ``;``; no config column (give settings in a JSON/YAML manifest).
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

from core.errors import ToolkitError

from .run import PART_KEYS, PartSpec, parse_part, parts_from_annotation
from .settings import STAGE_CONFIGS, stage_settings

ENTRY_KEYS = ("session", "name", "reference", "parts", "picks", "checkpoint", "predictions", "config")
PATH_PART_KEYS = tuple(k for k in PART_KEYS if k != "link")


@dataclass(frozen=True)
class BatchItem:
    """One session of a batch, every path resolved and every setting checked."""
    name: str
    session: Path
    reference: Path
    parts: tuple[PartSpec, ...]
    picks: Path | None = None
    checkpoint: Path | None = None
    predictions: tuple[Path, ...] = ()
    configs: dict = field(default_factory=dict)  # stage -> its settings object


def _configs(values, where: str) -> dict:
    """{stage: settings object} from {stage: {setting: value}}, each value checked; the gt stages follow
    recon's scene (pipeline.settings), and so do the stages left out (`build_stages` fills them in)."""
    if not isinstance(values, dict) or set(values) - set(STAGE_CONFIGS):
        raise ToolkitError(f"{where}: config must map stages ({', '.join(STAGE_CONFIGS)}) to settings, got {values!r}")
    for stage, v in values.items():
        if not isinstance(v, dict):
            raise ToolkitError(f"{where} [config.{stage}]: must be an object of setting -> value")
    return stage_settings(values, {st: f"{where} [config.{st}]" for st in values}, stages=tuple(values))


def _part_in_session(spec: str, session: Path) -> str:
    """The spec with its relative file paths made relative to the session folder."""
    bits = spec.split(":")
    for i, b in enumerate(bits[2:], 2):
        k, eq, v = b.partition("=")
        if eq and k in PATH_PART_KEYS and v and not Path(v).is_absolute():
            bits[i] = f"{k}={session / v}"
    return ":".join(bits)


def _path(value, base: Path, where: str, key: str, must_exist: bool = True) -> Path:
    if not isinstance(value, str) or not value:
        raise ToolkitError(f"{where} [{key}]: expected a path, got {value!r}")
    p = Path(value).expanduser()
    p = p if p.is_absolute() else base / p
    if must_exist and not p.exists():
        raise ToolkitError(f"{where} [{key}]: {p} not found")
    return p


def _as_list(value, where: str, key: str) -> list:
    if isinstance(value, str):
        return [v.strip() for v in value.split(";") if v.strip()]
    if isinstance(value, list) and all(isinstance(v, str) for v in value):
        return value
    raise ToolkitError(f"{where} [{key}]: expected a list of strings, got {value!r}")


def build_item(entry: dict, defaults: dict, base: Path, where: str) -> BatchItem:
    """One checked BatchItem from a manifest entry and the defaults."""
    if not isinstance(entry, dict):
        raise ToolkitError(f"{where}: expected an object with at least \"session\", got {entry!r}")
    unknown = sorted(set(entry) - set(ENTRY_KEYS))
    if unknown:
        raise ToolkitError(f"{where}: unknown key(s) {unknown}; valid: {list(ENTRY_KEYS)}")
    if "session" not in entry:
        raise ToolkitError(f"{where}: \"session\" (the session folder) is missing")
    e = {**defaults, **{k: v for k, v in entry.items() if v not in (None, "")}}
    session = _path(e["session"], base, where, "session")
    if not (session / "session.json").is_file():
        raise ToolkitError(f"{where} [session]: {session} holds no session.json (capture it first)")
    reference = _path(e["reference"], base, where, "reference") if "reference" in e \
        else _path("reference/object.ply", session, where, "reference (default)")
    try:
        parts = [parse_part(_part_in_session(s, session), session) for s in _as_list(e["parts"], where, "parts")] \
            if "parts" in e else parts_from_annotation(session)
    except ToolkitError as err:
        raise ToolkitError(f"{where}: {err}") from None
    base_cfg, own_cfg = defaults.get("config") or {}, entry.get("config") or {}
    for c, w in ((base_cfg, f"{where} (defaults)"), (own_cfg, where)):
        _configs(c, w)  # each checked where it is written
    configs = _configs({s: {**base_cfg.get(s, {}), **own_cfg.get(s, {})} for s in {*base_cfg, *own_cfg}}, where)
    return BatchItem(
        name=str(e.get("name") or session.name), session=session, reference=reference, parts=tuple(parts),
        picks=_path(e["picks"], base, where, "picks") if "picks" in e else None,
        checkpoint=_path(e["checkpoint"], base, where, "checkpoint") if "checkpoint" in e else None,
        predictions=tuple(_path(p, base, where, "predictions") for p in _as_list(e.get("predictions", []), where,
                                                                                  "predictions")),
        configs=configs)


def _read(path: Path):
    """The manifest's raw content: (defaults, entries)."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))
            if rows and None in rows[0]:
                raise ToolkitError(f"{path}: a row has more cells than the header")
            return {}, [{k.strip(): (v or "").strip() for k, v in r.items() if k} for r in rows]
        text = path.read_text()
        if suffix in (".yaml", ".yml"):
            import yaml

            doc = yaml.safe_load(text)
        elif suffix == ".json":
            doc = json.loads(text)
        else:
            raise ToolkitError(f"{path}: a manifest is a .json, .yaml/.yml or .csv file")
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ToolkitError(f"{path}: cannot read the manifest ({e}); fix the file (docs/batch.md)") from None
    except Exception as e:  # yaml.YAMLError (its import stays inside the YAML branch)
        if type(e).__module__.startswith("yaml"):
            raise ToolkitError(f"{path}: not valid YAML ({str(e).splitlines()[0]}); fix the file") from None
        raise
    if isinstance(doc, list):
        return {}, doc
    if not isinstance(doc, dict) or set(doc) - {"defaults", "sessions"} or not isinstance(doc.get("sessions"), list):
        raise ToolkitError(f"{path}: a manifest holds {{\"defaults\": {{...}}, \"sessions\": [...]}} or a list of sessions")
    defaults = doc.get("defaults") or {}
    if not isinstance(defaults, dict) or {"session", "name"} & set(defaults) or set(defaults) - set(ENTRY_KEYS):
        raise ToolkitError(f"{path} [defaults]: an object with keys among "
                           f"{[k for k in ENTRY_KEYS if k not in ('session', 'name')]}")
    return defaults, doc["sessions"]


def load_manifest(path) -> list[BatchItem]:
    """Every session of the manifest at ``path``, checked (a ToolkitError names the entry and the key)."""
    path = Path(path)
    if not path.is_file():
        raise ToolkitError(f"{path}: manifest not found (docs/batch.md shows its format)")
    defaults, entries = _read(path)
    if not entries:
        raise ToolkitError(f"{path}: the manifest lists no session")
    items = [build_item(e, defaults, path.parent, f"{path} [session {i + 1}]") for i, e in enumerate(entries)]
    for key in ("name", "session"):
        seen = {}
        for i, it in enumerate(items):
            v = getattr(it, key) if key == "name" else it.session.resolve()
            if v in seen:
                raise ToolkitError(f"{path}: sessions {seen[v] + 1} and {i + 1} have the same {key} ({v}); "
                                   "each session appears once, with a unique name")
            seen[v] = i
    return items
