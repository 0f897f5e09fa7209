"""Seeding an empty store with the shipped default checkpoint and its default sensors.

``service/default_model/`` holds a checkpoint (``model.safetensors`` + ``manifest.json``, made by ``tactile-train`` on
simulated data, provenance in its manifest) and ``sensors.json``: ``[{"id": "sim_tip_0", "model": "default",
"preprocess_overrides": {}, "notes": "..."}, ...]`` (or ``{"sensors": [...]}``). It is published through the store's
normal verification, as model ``default`` with aliases latest and production. Further shipped checkpoints
(``Settings.shipped_models``, e.g. ``tactip`` from ``service/tactip_model/``) are published the same way beside it,
with their own sensors.

Seeding creates only the shipped sensors the store has no record of: an existing record (say ``sim_tip_0`` with an
operator's notes and ``preprocess_overrides``, left behind when every model was removed) is kept as it is.
"""

from __future__ import annotations

import json
from pathlib import Path

from model_store import ConflictError, ModelStore, SensorRecord
from service.logs import get_logger

log = get_logger("seed")


def seed_store_if_empty(
    store: ModelStore, default_dir: Path, name: str = "default", shipped: dict[str, Path] | None = None
) -> bool:
    """Publish the default checkpoint, the other shipped ones and their sensors when the store has no models;
    True when it did."""
    if store.list_models():
        return False
    seeded = _seed_one(store, Path(default_dir), name, required=True)
    for other, folder in (shipped or {}).items():
        if other == name:
            continue
        seeded = _seed_one(store, Path(folder), other, required=False) or seeded
    return seeded


def _seed_one(store: ModelStore, folder: Path, name: str, required: bool) -> bool:
    weights = folder / "model.safetensors"
    manifest_path = folder / "manifest.json"
    if not weights.is_file() or not manifest_path.is_file():
        if required:
            log.warning(
                "the store is empty and there is no default checkpoint to seed it with; nothing will be served until a "
                "model is published (tactile-train ... or POST /v1/models/{name}/versions)",
                extra={"store": str(store.root), "default_model_dir": str(folder)},
            )
        else:
            log.warning(
                "shipped model folder has no checkpoint; not seeded", extra={"model": name, "path": str(folder)}
            )
        return False
    from tactile.checkpoint import validate_checkpoint

    manifest = json.loads(manifest_path.read_text())
    info = store.publish(name, weights, manifest, aliases=("latest", "production"), validate=validate_checkpoint)
    log.info("seeded the empty store with a shipped model", extra={"model": info.name, "version": info.version})
    sensors_path = folder / "sensors.json"
    if sensors_path.is_file():
        raw = json.loads(sensors_path.read_text())
        entries = raw.get("sensors", []) if isinstance(raw, dict) else raw
        created, kept = [], []
        for entry in entries:
            record = SensorRecord(
                id=entry["id"],
                model=entry.get("model", name),
                preprocess_overrides=entry.get("preprocess_overrides") or {},
                notes=entry.get("notes", ""),
            )
            # Only sensors the store does not know: a record an operator edited (notes, overrides, binding) is theirs.
            try:
                store.put_sensor(record, replace=False)
            except ConflictError:
                kept.append(record.id)
            else:
                created.append(record.id)
        log.info("registered the shipped sensors", extra={"model": name, "sensors": created})
        if kept:
            log.info("kept the existing records of shipped sensors as they are", extra={"model": name, "sensors": kept})
    else:
        log.warning(
            "the shipped checkpoint has no sensors.json; no sensors registered", extra={"path": str(sensors_path)}
        )
    return True
