"""The prepared trial: everything the numerical core needs, as plain arrays.

``prepare`` (the only step that runs OpenSim) produces one of these per trial. It is saved as
an ``.npz`` of arrays (read with ``allow_pickle=False``) plus a JSON file of names and metadata,
so a results folder from elsewhere can never run code when it is loaded.

Shapes use F frames, M muscles, C matched coordinates (one reserve each), G activation-grid
points, J joints, A = M + C actuators (muscles first, then reserves).
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
from .errors import PreparedTrialError

FORMAT_VERSION = 2  # 2: trial.json carries the SHA-256 of itself and of arrays.npz

ARRAY_FIELDS = (
    "time", "q", "qdot", "id_moments", "moment_arms", "activation_grid", "active_capacity",
    "passive_force", "tendon_force", "max_isometric_force", "min_activation", "reserve_strength",
    "reaction_base", "reaction_map", "grf_vertical",
)


def leg_muscles(muscles: tuple[str, ...], leg: str) -> tuple[str, ...]:
    """The muscles of one leg (Rajagopal naming: suffix ``_l`` or ``_r``)."""
    return tuple(m for m in muscles if m.endswith("_" + leg))


@dataclass
class PreparedTrial:
    """Per-frame arrays of one trial (see module docstring for the shape letters).

    moment_arms[f, m, c]       moment arm of muscle m about coordinate c (m; rad-based)
    active_capacity[f, g, m]   force along the tendon per unit activation at grid activation g
                               (max isometric force x active force-length x force-velocity x
                               cos pennation) after the muscle is equilibrated at activation g
    passive_force[f, g, m]     passive fibre force along the tendon, same equilibrium
    tendon_force[f, g, m]      tendon force OpenSim reports at that equilibrium (post-hoc report)
    reaction_base[f, j, 6]     joint reaction (moment xyz, force xyz) with every actuator at zero
    reaction_map[f, j, 6, a]   change of that reaction per newton (or N.m) of actuator a
    id_moments[f, c]           inverse-dynamics generalised forces of the matched coordinates
    grf_vertical[f, 2]         vertical ground reaction force under the left and right foot (N)
    """

    name: str
    muscles: tuple[str, ...]
    coordinates: tuple[str, ...]  # matched coordinates; reserve c acts on coordinates[c]
    all_coordinates: tuple[str, ...]  # columns of q and qdot
    joints: tuple[str, ...]
    leg: str
    body_weight_n: float
    tendon: str
    initial_activation: float
    time: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    id_moments: np.ndarray
    moment_arms: np.ndarray
    activation_grid: np.ndarray
    active_capacity: np.ndarray
    passive_force: np.ndarray
    tendon_force: np.ndarray
    max_isometric_force: np.ndarray
    min_activation: np.ndarray
    reserve_strength: np.ndarray
    reaction_base: np.ndarray
    reaction_map: np.ndarray
    grf_vertical: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return self.time.size

    @property
    def n_muscles(self) -> int:
        return len(self.muscles)

    @property
    def leg_muscles(self) -> tuple[str, ...]:
        """The analysed leg's muscles (the ones a run samples weights for)."""
        return leg_muscles(self.muscles, self.leg)

    # typed views of what prepare and apply_effects record in ``meta``

    @property
    def cache_key(self) -> str:
        """SHA-256 of the prepare inputs, configuration and versions ('' for hand-made trials)."""
        return self.meta.get("cache_key", "")

    @property
    def effects(self) -> list:
        """Simulated model changes applied after prepare (``effects.apply_effects``), in order."""
        return self.meta.get("effects", [])

    @property
    def versions(self) -> dict:
        return self.meta.get("versions", {})

    @property
    def input_sha256(self) -> dict:
        return self.meta.get("input_sha256", {})

    @property
    def coordinates_span(self) -> tuple[float, float]:
        """First and last time of the coordinates file (s): the recorded cycle around the window
        (the window itself for hand-made trials)."""
        span = self.meta.get("coordinates_span_s", [self.time[0], self.time[-1]])
        return float(span[0]), float(span[1])

    @property
    def all_tendons_rigid(self) -> bool:
        """True when no muscle has a compliant tendon, whatever ``tendon`` says (a model's own
        ``ignore_tendon_compliance`` flags); False when prepare did not record them."""
        return self.tendon == "rigid" or all(self.meta.get("muscle_tendon_rigid", [False]))

    def check(self) -> None:
        F, M, C, G, J = (self.time.size, len(self.muscles), len(self.coordinates),
                         self.activation_grid.size, len(self.joints))
        expected = {
            "q": (F, len(self.all_coordinates)), "qdot": (F, len(self.all_coordinates)),
            "id_moments": (F, C), "moment_arms": (F, M, C), "active_capacity": (F, G, M),
            "passive_force": (F, G, M), "tendon_force": (F, G, M), "max_isometric_force": (M,),
            "min_activation": (M,), "reserve_strength": (C,), "reaction_base": (F, J, 6),
            "reaction_map": (F, J, 6, M + C), "grf_vertical": (F, 2),
        }
        for key, shape in expected.items():
            arr = getattr(self, key)
            if arr.shape != shape:
                raise PreparedTrialError(f"{self.name}: {key} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise PreparedTrialError(f"{self.name}: {key} holds non-finite values")
        if G > 1 and not np.all(np.diff(self.activation_grid) > 0):
            raise PreparedTrialError(f"{self.name}: activation grid is not increasing")

    # --- persistence ------------------------------------------------------------------------

    def save(self, folder: str | Path) -> Path:
        """Write ``arrays.npz`` and ``trial.json`` atomically into ``folder``."""
        self.check()
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        tmp_npz = folder / "arrays.tmp.npz"
        np.savez(tmp_npz, **{k: getattr(self, k) for k in ARRAY_FIELDS})
        info = {
            "format_version": FORMAT_VERSION,
            **{f.name: getattr(self, f.name) for f in fields(self) if f.name not in ARRAY_FIELDS},
            "arrays_sha256": _sha256(tmp_npz.read_bytes()),
        }
        info = json.loads(json.dumps(info, default=_jsonable))
        info["content_sha256"] = _content_digest(info)  # the whole entry is covered: a changed byte is caught
        tmp_json = folder / "trial.tmp.json"
        tmp_json.write_text(json.dumps(info, indent=1))
        tmp_npz.replace(folder / "arrays.npz")
        tmp_json.replace(folder / "trial.json")
        return folder

    @classmethod
    def load(cls, folder: str | Path) -> PreparedTrial:
        folder = Path(folder)
        meta_path, npz_path = folder / "trial.json", folder / "arrays.npz"
        if not meta_path.is_file() or not npz_path.is_file():
            raise PreparedTrialError(f"no prepared trial in {folder} (run `mcmc-coord prepare CONFIG`)")
        try:
            info = json.loads(meta_path.read_bytes().decode("utf-8"))
            if not isinstance(info, dict):
                raise ValueError("trial.json is not a JSON object")
            if info.get("format_version") != FORMAT_VERSION:
                raise PreparedTrialError(f"{folder}: prepared with another format version; prepare again")
            if info.pop("content_sha256", None) != _content_digest(info):
                raise ValueError("trial.json differs from what was written (its SHA-256 does not match)")
            npz_bytes = npz_path.read_bytes()
            if _sha256(npz_bytes) != info.pop("arrays_sha256", None):
                raise ValueError("arrays.npz differs from what was written (its SHA-256 does not match)")
            with np.load(io.BytesIO(npz_bytes), allow_pickle=False) as npz:
                arrays = {k: npz[k] for k in ARRAY_FIELDS}
        except PreparedTrialError:
            raise
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            # a truncated or changed entry fails its hash here: prepare rebuilds the entry
            raise PreparedTrialError(f"damaged prepared trial in {folder}: {exc}") from None
        info.pop("format_version")
        for key in ("muscles", "coordinates", "all_coordinates", "joints"):
            info[key] = tuple(info[key])
        trial = cls(**info, **arrays)
        trial.check()
        return trial


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _content_digest(info: dict) -> str:
    """SHA-256 of trial.json's content without its own digest (key order and layout do not matter)."""
    return _sha256(json.dumps({k: v for k, v in info.items() if k != "content_sha256"}, sort_keys=True).encode())


def _jsonable(obj):
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    return str(obj)
