"""The map manifest: what a map's descriptors mean (model, dimension, preprocessing).

The manifest is small JSON written with ``dad_ros.util.atomic_write`` (temporary file, fsync,
rename, directory fsync), so a reader sees either the old or the new version, never a torn
one. It is checked before anything else in the map is trusted: descriptors from another model
are meaningless to compare against.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from dad_ros.mapping.errors import MapCorruptError, MapError, MapMismatchError
from dad_ros.util import atomic_write
from dad_ros.util.jsontypes import JsonDict, JsonObject

FORMAT = 'dad_ros.map'
VERSION = 1
MANIFEST_NAME = 'manifest.json'

#: What a caller names its model by: a string, a dict of parts (JSON-serialisable), or None.
Fingerprint = str | Mapping[str, object] | None

#: How the mismatch errors tell a user to start over instead.
START_OVER = 'open it with MapOptions(on_mismatch="new") to start a new map'


def normalize_fingerprint(fingerprint: Fingerprint) -> JsonDict | None:
    """Bring a fingerprint to one comparable form.

    A plain string names a single model (for example the base weights' sha256); a dict may hold
    several parts (``{'base': ..., 'dad': ...}``). Keys are sorted so order never matters.
    """
    if fingerprint is None:
        return None
    if isinstance(fingerprint, str):
        return {'model': fingerprint}
    if isinstance(fingerprint, dict):
        try:
            normal: JsonDict = json.loads(json.dumps(fingerprint, sort_keys=True))
            return normal
        except (TypeError, ValueError) as err:
            msg = f'map fingerprint must be JSON-serialisable: {err}'
            raise MapError(msg) from None
    msg = f'map fingerprint must be a string or a dict, not {type(fingerprint).__name__}'
    raise MapError(msg)


def json_settings(values: Mapping[str, object] | None) -> JsonDict:
    """Settings as they read back from JSON (keys sorted), the form maps store and compare."""
    settings: JsonDict = json.loads(json.dumps(dict(values or {}), sort_keys=True))
    return settings


def fingerprint_text(fingerprint: JsonDict | None) -> str:
    """One-line canonical text of a normalised fingerprint, for messages and the database."""
    return json.dumps(fingerprint, sort_keys=True, separators=(',', ':'))


@dataclass(frozen=True)
class Manifest:
    """What every descriptor in a map was made with."""

    dim: int
    fingerprint: JsonDict | None = None
    preprocessing: JsonDict = field(default_factory=dict)
    created: float = field(default_factory=time.time)
    index: JsonDict = field(default_factory=dict)
    format: str = FORMAT
    version: int = VERSION

    def to_json(self) -> JsonObject:
        """Plain dict for ``json.dump``."""
        return {
            'format': self.format,
            'version': self.version,
            'dim': self.dim,
            'metric': 'inner_product',
            'fingerprint': self.fingerprint,
            'preprocessing': self.preprocessing,
            'created': self.created,
            'index': self.index,
        }

    def check(self, dim: int | None, fingerprint: Fingerprint, where: Path,
              preprocessing: Mapping[str, object] | None = None) -> None:
        """Raise MapMismatchError naming both sides when the caller's model is not this map's.

        Each of ``dim``, ``fingerprint`` and ``preprocessing`` is only compared when given;
        preprocessing also not when the map recorded none (maps from before it was stored).
        """
        if dim is not None and int(dim) != self.dim:
            msg = (f'map {where} holds {self.dim}-d descriptors but the model gives {dim}-d; '
                   f'{START_OVER}')
            raise MapMismatchError(msg)
        if fingerprint is not None:
            wanted = normalize_fingerprint(fingerprint)
            if wanted != self.fingerprint:
                msg = (f'map {where} was built with model fingerprint '
                       f'{fingerprint_text(self.fingerprint)} but the model has '
                       f'{fingerprint_text(wanted)}; {START_OVER}')
                raise MapMismatchError(msg)
        if preprocessing and self.preprocessing:
            settings = json_settings(preprocessing)
            if settings != self.preprocessing:
                msg = (f'map {where} was built with preprocessing '
                       f'{json.dumps(self.preprocessing)} but the model uses '
                       f'{json.dumps(settings)}; {START_OVER}')
                raise MapMismatchError(msg)


def read_manifest(path: Path) -> Manifest:
    """Read and validate ``manifest.json``; every problem names the file."""
    try:
        raw = json.loads(path.read_text(encoding='utf-8'))
    except FileNotFoundError:
        msg = f'map manifest {path} is missing'
        raise MapCorruptError(msg) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        msg = f'map manifest {path} is unreadable or corrupt: {err}'
        raise MapCorruptError(msg) from None
    if not isinstance(raw, dict) or raw.get('format') != FORMAT:
        msg = f'{path} is not a dad_ros map manifest (format {FORMAT!r} expected)'
        raise MapCorruptError(msg)
    if raw.get('version') != VERSION:
        msg = (f'map manifest {path} has format version {raw.get("version")!r}; this dad_ros '
               f'reads version {VERSION}')
        raise MapCorruptError(msg)
    dim = raw.get('dim')
    if not isinstance(dim, int) or dim <= 0:
        msg = f'map manifest {path} has an invalid dim {dim!r}'
        raise MapCorruptError(msg)
    fingerprint = raw.get('fingerprint')
    if fingerprint is not None and not isinstance(fingerprint, dict):
        msg = f'map manifest {path} has an invalid fingerprint {fingerprint!r}'
        raise MapCorruptError(msg)
    preprocessing = raw.get('preprocessing') or {}
    if not isinstance(preprocessing, dict):
        msg = f'map manifest {path} has invalid preprocessing settings {preprocessing!r}'
        raise MapCorruptError(msg)
    index = raw.get('index') or {}
    if not isinstance(index, dict):
        msg = f'map manifest {path} has invalid index settings {index!r}'
        raise MapCorruptError(msg)
    return Manifest(dim=dim, fingerprint=fingerprint, preprocessing=preprocessing,
                    created=float(raw.get('created', 0.0)), index=index)


def write_manifest(path: Path, manifest: Manifest) -> None:
    """Write the manifest atomically (a reader sees the old or the new one, never a torn one)."""
    text = json.dumps(manifest.to_json(), indent=2, sort_keys=True) + '\n'
    try:
        atomic_write(path, text)
    except OSError as err:
        msg = f'cannot write {path}: {err}'
        raise MapError(msg) from None
