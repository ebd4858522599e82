"""Mass priors for re-estimation: flat (A9), one fixed Gaussian, or a CM-GP fitted to a
dataset of (shape, mass) pairs; the JSON files that hold them (host side).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax.errors import InputError
from vtcm_jax.geometry.superquadric import canonical
from vtcm_jax.io.files import file_problem, write_json_atomic
from vtcm_jax.util.padding import capacity

FLAT = (cmgp.PRIOR_MEAN, cmgp.PRIOR_VAR)  # the paper's flat prior N(0.5, 0.25^2), kg and kg^2


@dataclass
class Prior:
    """A mass prior: ``kind`` is "flat", "fixed" (mean, var) or "cm" (a CM-GP, fitted on first
    use to the dataset ``data = (X, y)`` with the named model ``gp_model``, a key of
    :data:`vtcm_jax.cmgp.MODELS`). ``source`` and ``digest`` (SHA-256 of the file) say where it
    came from; :meth:`describe` is what the results file records."""

    kind: str
    mean: float = FLAT[0]
    var: float = FLAT[1]
    gp: cmgp.Model | None = None
    data: tuple | None = field(default=None, repr=False)
    gp_model: str = "calibrated"
    source: str = "flat"
    digest: str = ""

    def model(self) -> cmgp.Model:
        if self.gp is None:
            X, y = self.data
            cap = capacity(X.shape[0], minimum=cmgp.CAPACITY)
            self.gp = cmgp.fit(X, y, capacity=cap, **cmgp.MODELS[self.gp_model])
        return self.gp

    def for_shapes(self, betas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = betas.shape[0]
        if self.kind == "cm":
            # the loop's GP inputs are duality representatives (explore.prepare)
            mu, var = cmgp.predict(self.model(), canonical(jnp.asarray(betas)))
            return np.asarray(mu), np.asarray(var)
        return np.full(n, self.mean), np.full(n, self.var)

    def describe(self) -> dict:
        d = {"kind": self.kind}  # the file's content (sha256) counts, not where it lies
        if self.kind == "fixed":
            d.update(mean=float(self.mean), std=float(np.sqrt(self.var)))
        if self.kind == "cm":
            d["model"] = self.gp_model
        if self.digest:
            d["sha256"] = self.digest
        return d


def save_gp_dataset(path: str, X, y, *, extra: dict | None = None) -> None:
    """Write a CM-GP dataset ``{"X": [[eps1, eps2, ax, ay, az], ...], "y": [kg, ...]}`` (atomic);
    ``extra`` adds fields, such as ``"model"`` (a key of :data:`vtcm_jax.cmgp.MODELS`)."""
    doc = {"X": np.asarray(X, float).tolist(), "y": np.asarray(y, float).tolist()}
    doc.update(extra or {})
    write_json_atomic(path, doc)


MASS_RANGE = cmgp.MASS_RANGE  # kg (see there): the logs' masses are checked against it too


def _checked(path: str, fn, *args, **kw):
    """``fn(*args, **kw)`` (a cmgp check), its InputError prefixed with the --prior file."""
    try:
        return fn(*args, **kw)
    except InputError as e:
        raise InputError(f"--prior: {path}: {e}") from None


def load_prior(spec: str, *, default_gp: str) -> Prior:
    """``flat``, ``cm`` (the dataset at ``default_gp``), or a JSON file: either
    ``{"mass_mean": kg, "mass_std": kg}`` or a CM-GP dataset ``{"X": [...], "y": [...]}``, with
    an optional ``"model"`` (:data:`vtcm_jax.cmgp.MODELS`; default "calibrated"), the CM-GP
    model that wrote it, which the prior is fitted with.
    The file is checked now; a CM-GP is fitted on first use (:meth:`Prior.model`)."""
    if spec == "flat":
        return Prior("flat")
    path = default_gp if spec == "cm" else spec
    why = file_problem(path)
    if why:
        hint = (
            " (run `vtcm demo` first, which writes it, or pass --prior FILE)"
            if spec == "cm" and why == "no such file"
            else ""
        )
        raise InputError(f"--prior: {path}: {why}{hint}")
    try:
        with open(path, "rb") as f:
            raw = f.read()
        doc = json.loads(raw)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"--prior: {path}: not a JSON file ({e})") from None
    src = dict(source=os.path.abspath(path), digest=hashlib.sha256(raw).hexdigest())
    if not isinstance(doc, dict):
        raise InputError(f"--prior: {path}: expected a JSON object")
    if "mass_mean" in doc:
        try:
            if any(isinstance(doc.get(k), (bool, str)) for k in ("mass_mean", "mass_std")):
                raise TypeError  # JSON true or "0.5": not a number
            mean, std = float(doc["mass_mean"]), float(doc["mass_std"])
        except (KeyError, TypeError, ValueError):
            raise InputError(
                f"--prior: {path}: needs numeric mass_mean and mass_std (kg)"
            ) from None
        if not (np.isfinite(mean) and np.isfinite(std) and mean > 0 and std > 0):
            raise InputError(f"--prior: {path}: mass_mean and mass_std must be > 0")
        _checked(path, cmgp.check_masses, mean, "mass_mean", least=MASS_RANGE[0])
        _checked(path, cmgp.check_masses, std, "mass_std", least=MASS_RANGE[0])
        return Prior("fixed", mean, std**2, **src)
    if "X" in doc and "y" in doc:
        try:
            X, y = np.asarray(doc["X"], float), np.asarray(doc["y"], float)
        except (TypeError, ValueError):
            raise InputError(f"--prior: {path}: X and y must be numeric arrays") from None
        model = doc.get("model", "calibrated")
        if not isinstance(model, str) or model not in cmgp.MODELS:
            raise InputError(f"--prior: {path}: model must be one of "
                             f"{', '.join(cmgp.MODELS)}, got {model!r}")
        if X.size == 0:
            return Prior("flat", **src)  # an empty dataset is the flat prior (A9)
        if X.ndim != 2 or X.shape[1] != 5 or y.shape != (X.shape[0],):
            raise InputError(f"--prior: {path}: expected X [n, 5] and y [n], got X "
                             f"{list(X.shape)} and y {list(y.shape)}")
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(y))):
            raise InputError(f"--prior: {path}: X and y must be finite")
        _checked(path, cmgp.check_masses, y, "y")  # estimates: below a gram is possible
        _checked(path, cmgp.check_shapes, X, "X")
        return Prior("cm", data=(X, y), gp_model=model, **src)
    raise InputError(f"--prior: {path}: expected mass_mean/mass_std or X/y fields")
