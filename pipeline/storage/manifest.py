"""Manifests: load (bounded), check URLs and the schema, resolve shard and table URLs. Any fsspec
URL. The prepare job builds them (``pipeline/prepare/manifest_writer.py``)."""

from __future__ import annotations

import hashlib
import json

import jsonschema

from pipeline.settings.datasets import DATASETS
from pipeline.settings.resources import SCHEMA_PATH
from pipeline.storage.remote import NotRegularFileError, RemoteReadError, check_relative_url, read_url
from viewbridge.errors import UserError

FORMAT = "viewbridge-shards/1"
MAX_MANIFEST_BYTES = 256 << 20  # read at most this much (+1) of a manifest: an endless body is refused


class ManifestError(UserError):
    pass




def load_manifest(url: str, allow_unsafe: bool = False) -> dict:
    """Read and schema-check a manifest from a path or fsspec URL.

    Shard URLs must be relative to the manifest and stay inside its folder (no ``pipe:``, no
    absolute paths, no ``..``) unless ``allow_unsafe``.
    """
    return read_manifest(url, allow_unsafe)[0]


def read_manifest(url: str, allow_unsafe: bool = False) -> tuple[dict, str]:
    """(the checked manifest, the sha256 of its bytes): :func:`load_manifest` with the digest that
    checkpoints and result files record as the dataset's identity."""
    try:
        raw = read_url(url, max_bytes=MAX_MANIFEST_BYTES)
        if len(raw) > MAX_MANIFEST_BYTES:
            raise ManifestError(f"{url}: larger than {MAX_MANIFEST_BYTES} bytes; not a manifest")
        manifest = json.loads(raw)
    except FileNotFoundError:
        raise ManifestError(f"{url}: manifest not found (a dataset exists only once its "
                            "manifest.json is written)") from None
    except (RemoteReadError, NotRegularFileError) as err:  # after every retry; a FIFO or device
        raise ManifestError(f"{url}: manifest could not be read ({err})") from None
    except ValueError as err:  # bad JSON, bad UTF-8
        raise ManifestError(f"{url}: not valid JSON ({str(err).splitlines()[0][:200]})") from None
    except RecursionError:
        raise ManifestError(f"{url}: not valid JSON (nested too deeply)") from None
    except OSError as err:  # a folder, no permission, a server that keeps failing (after retries)
        raise ManifestError(f"{url}: manifest could not be read ({err})") from None
    if not isinstance(manifest, dict):
        raise ManifestError(f"{url}: schema violation at (top level): expected a JSON object, found "
                            f"{type(manifest).__name__}")
    checked = json.loads(json.dumps(manifest))
    for shard in checked.get("shards", []) if isinstance(checked.get("shards"), list) else []:
        if isinstance(shard, dict) and "url" in shard:
            if not allow_unsafe:
                check_relative_url(str(shard["url"]), url)
            shard["url"] = "checked.tar"
    tables = checked.get("tables", {})
    if not allow_unsafe and isinstance(tables, dict):
        for value in tables.values():
            check_relative_url(str(value), url)
    validate(checked, url)
    return manifest, hashlib.sha256(raw).hexdigest()


def manifest_schema() -> dict:
    """The manifest's JSON schema, its ``dataset`` enum from the dataset descriptions
    (``pipeline/settings/datasets.py``; a test keeps the published file's enum equal to it)."""
    schema = json.loads(SCHEMA_PATH.read_text())
    schema["properties"]["dataset"]["enum"] = list(DATASETS)
    return schema


def validate(manifest: dict, url: str = "manifest") -> None:
    schema = manifest_schema()
    try:
        jsonschema.validate(manifest, schema)
    except jsonschema.ValidationError as err:
        where = "/".join(str(p) for p in err.absolute_path) or "(top level)"
        message = err.message.splitlines()[0][:200]
        raise ManifestError(f"{url}: schema violation at {where}: {message}") from None


TABLES = ("index", "quarantine")


def table_url(manifest_url: str, manifest: dict, name: str) -> str:
    """URL of a dataset table (``index`` or ``quarantine``): where the manifest's ``tables`` says
    (a published copy's content-addressed path), else ``<name>.parquet`` beside the manifest."""
    return shard_url(manifest_url, manifest.get("tables", {}).get(name, f"{name}.parquet"))


def shard_url(manifest_url: str, relative: str) -> str:
    """Absolute URL of a shard named relative to the manifest."""
    base = manifest_url.rsplit("/", 1)[0] if "/" in manifest_url else "."
    return f"{base}/{relative}"
