"""
RL Baselines3 Zoo integration: :func:`register` (run by the ``.pth`` startup hook when ``rl_zoo3`` is
imported, or by ``sb3-speq-zoo``) adds SPEQ, its sampler and its YAML to RL Zoo's tables (docs/zoo.md).
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import pprint
from collections import OrderedDict
from dataclasses import asdict, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any

#: algorithm names this package adds to RL Zoo, each with its YAML; the Optuna sampler is SPEQ's
ZOO_ALGOS = ("speq", "speq_crossq")
#: the line after which RL Zoo's ``read_hyperparameters`` prints the hyperparameters it read
_ZOO_HYPERPARAMS_HEADER = "Default hyperparameters for environment"


def hyperparams_path(algo: str = "speq") -> Path:
    """The RL Zoo YAML ``{algo}.yml`` shipped in ``sb3_speq/hyperparams`` (the repository's ``hyperparams/`` links to it)."""
    return Path(str(resources.files("sb3_speq.hyperparams") / f"{algo}.yml"))


def register() -> None:
    """Register SPEQ and SPEQ on CrossQ (``speq_crossq``) with RL Zoo (idempotent). Requires ``rl_zoo3``."""
    import rl_zoo3.exp_manager as exp_manager
    import rl_zoo3.hyperparams_opt as hyperparams_opt
    from rl_zoo3.utils import ALGOS

    from sb3_speq import SPEQ
    from sb3_speq.crossq import SPEQCrossQ
    from sb3_speq.zoo.hyperparams_opt import convert_speq_params, sample_speq_params

    ALGOS["speq"] = SPEQ
    ALGOS["speq_crossq"] = SPEQCrossQ
    hyperparams_opt.HYPERPARAMS_SAMPLER["speq"] = sample_speq_params
    hyperparams_opt.HYPERPARAMS_CONVERTER["speq"] = convert_speq_params
    manager = exp_manager.ExperimentManager
    if not getattr(manager, "_sb3_speq_patched", False):
        manager.__init__ = _default_config(manager.__init__)  # type: ignore[method-assign]
        for name, replacement in [
            ("objective", _objective),
            ("hyperparameters_optimization", _optimize),
            ("read_hyperparameters", _read_hyperparameters),
        ]:
            setattr(manager, name, _for_speq(getattr(manager, name), replacement))
        manager._sb3_speq_patched = True  # type: ignore[attr-defined]


def _default_config(init: Any) -> Any:
    """Use this package's YAML for SPEQ unless the user passed ``--conf-file``."""

    @functools.wraps(init)
    def wrapper(self: Any, args: Any, algo: str, *rest: Any, config: str | None = None, **kwargs: Any) -> None:
        if config is None and algo in ZOO_ALGOS:
            config = str(hyperparams_path(algo))
        init(self, args, algo, *rest, config=config, **kwargs)

    return wrapper


def _for_speq(original: Any, replacement: Any) -> Any:
    """An ``ExperimentManager`` method: ``replacement(self, original, ...)`` for SPEQ, ``original`` otherwise."""

    @functools.wraps(original)
    def method(self: Any, *args: Any) -> Any:
        return replacement(self, original, *args) if self.algo == "speq" else original(self, *args)

    return method


def _read_hyperparameters(self: Any, read: Any) -> Any:
    """
    ``--trial-id`` (trial 0 too): the trial's parameters over the YAML's, merged into its ``policy_kwargs`` and
    ``early_stopping`` (RL Zoo replaces them, losing e.g. ``net_arch``), and ``-params`` over both.
    """
    from sb3_speq.zoo import hyperparams_opt

    trial_id = self.trial_id
    if not (self.storage and self.study_name) or trial_id is None:
        return read(self)
    self.trial_id = None
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):  # RL Zoo prints the YAML's values: the trial's are printed below
            hyperparams, _ = read(self)
    finally:
        self.trial_id = trial_id
    print(printed.getvalue().split(_ZOO_HYPERPARAMS_HEADER)[0], end="")
    print(f"Loading trial {trial_id} of study {self.study_name!r}")
    params = self.load_trial(self.storage, self.study_name, trial_id, convert=False)
    base = hyperparams.get("policy_kwargs")
    base = eval(base) if isinstance(base, str) else dict(base or {})  # RL Zoo evaluates the YAML's string later too
    with hyperparams_opt.sampling(base):
        converted = hyperparams_opt.convert_speq_params(params, _as_dict(hyperparams.get("early_stopping")))
    custom = self.custom_hyperparams or {}
    hyperparams.update({k: v for k, v in converted.items() if k not in custom})
    saved = OrderedDict(sorted(hyperparams.items()))
    print(f"Hyperparameters of trial {trial_id} (the YAML's, the trial's over them, -params over both):")
    pprint.pprint(saved)
    return hyperparams, saved


def _optimize(self: Any, optimize: Any) -> Any:
    """
    A ``--storage`` (database or journal file) through :mod:`sb3_speq.zoo.storage`: a study that exists with other
    directions is refused before any trial; a database's trials send heartbeats every ``SB3_SPEQ_HEARTBEAT_INTERVAL`` s.
    """
    if self.storage is None:
        return optimize(self)
    import optuna

    from sb3_speq.zoo.storage import HEARTBEAT_INTERVAL, open_storage, open_study

    storage = open_storage(self.storage, int(os.environ.get("SB3_SPEQ_HEARTBEAT_INTERVAL", HEARTBEAT_INTERVAL)) or None)
    journal = self.storage.endswith(".log")
    original = optuna.create_study

    def create_study(*, study_name: str | None = None, direction: str = "maximize", **kwargs: Any) -> optuna.Study:
        kwargs.pop("storage", None), kwargs.pop("load_if_exists", None)
        if study_name is None:
            if journal:  # a new study of its own, as RL Zoo makes it: no existing directions to refuse
                return original(storage=storage, direction=optuna.study.StudyDirection[direction.upper()], **kwargs)
            raise ValueError("--study-name is needed with a database --storage: without it every worker makes its own study")
        return open_study(storage, study_name, [direction], **kwargs)

    optuna.create_study = create_study  # type: ignore[assignment]
    try:
        return optimize(self)
    finally:
        optuna.create_study = original


def _as_dict(early_stopping: Any) -> dict[str, Any] | None:
    """The configured early stopping (a YAML mapping, or an ``EarlyStopping`` from ``-params``) as a dict."""
    return asdict(early_stopping) if is_dataclass(early_stopping) and not isinstance(early_stopping, type) else early_stopping


def _objective(self: Any, objective: Any, trial: Any) -> float:
    """The sampler learns the YAML's ``policy_kwargs`` (merged, not replaced), the budget and the ``-params`` keys."""
    from sb3_speq.common.schedule import LEARNING_STARTS
    from sb3_speq.zoo import hyperparams_opt

    custom, config = dict(self.custom_hyperparams or {}), self._hyperparams
    pinned = set(custom)
    if "dropout_rate" in (custom.get("policy_kwargs") or {}):  # a dict, or the string RL Zoo evaluates later
        pinned.add("dropout_rate")
    experiment = {
        "n_timesteps": int(self.n_timesteps),
        "learning_starts": int(config.get("learning_starts", LEARNING_STARTS)),
        "stabilization_freq": config.get("stabilization_freq"),
        "early_stopping": _as_dict(config.get("early_stopping")),
        "pinned": pinned,
    }
    with hyperparams_opt.sampling(dict(config.get("policy_kwargs") or {}), experiment):
        return objective(self, trial)
