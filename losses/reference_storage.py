"""Reference transitions (phi(s), phi(s')) for the AMP discriminator, stored on disk.

:class:`ReferenceTransitions` wraps a TorchRL :class:`~torchrl.data.TensorDictReplayBuffer` of
projected transitions. It is filled from rollouts of the reference policy (:meth:`extend`),
written to a directory (:meth:`save`: a memory-mapped TensorDict plus ``metadata.json`` holding
the projection spec and the provenance), and loaded back memory-mapped (:meth:`load`) so large
reference sets are not read into RAM. Loading data whose projection spec differs from the one a
discriminator expects raises a :class:`ValueError` naming both specs.

Stored layout (also what :meth:`sample` returns)::

    amp_state            (N, state_dim)   phi(s)
    ("next", "amp_state") (N, state_dim)   phi(s')
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer, TensorStorage

__all__ = ["ReferenceProvenance", "ReferenceTransitions", "check_projection_spec", "normalize_projection_spec"]

#: Keys of phi(s) and phi(s') inside the stored data and the sampled minibatches.
STATE_KEY: NestedKey = "amp_state"
NEXT_STATE_KEY: NestedKey = ("next", "amp_state")

_FORMAT = "pamp.reference_transitions/1"
_METADATA_FILE = "metadata.json"
_DATA_DIR = "transitions"


def normalize_projection_spec(spec: Mapping[str, Any]) -> dict[str, Any]:
    """The spec as plain JSON types (tuples become lists), so equal specs compare equal."""
    if not isinstance(spec, Mapping):
        raise TypeError(f"a projection spec must be a mapping, got {type(spec).__name__}")
    if "out_size" not in spec:
        raise KeyError(f"projection spec {dict(spec)} has no 'out_size' entry")
    return json.loads(json.dumps(dict(spec)))


def check_projection_spec(expected: Mapping[str, Any], found: Mapping[str, Any], *, context: str = "") -> None:
    """Raises :class:`ValueError` naming both specs if ``found`` differs from ``expected``."""
    expected_json, found_json = normalize_projection_spec(expected), normalize_projection_spec(found)
    if expected_json != found_json:
        where = f" ({context})" if context else ""
        raise ValueError(
            f"projection spec mismatch{where}:\n  expected: {json.dumps(expected_json)}\n"
            f"  found:    {json.dumps(found_json)}"
        )


@dataclass(frozen=True)
class ReferenceProvenance:
    """Where reference data came from: the policy, the env, how many env steps, anything else."""

    source_policy: str
    env: str
    num_steps: int
    extra: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.num_steps, int) or self.num_steps < 0:
            raise ValueError(f"ReferenceProvenance.num_steps must be a non-negative int, got {self.num_steps!r}")
        try:
            json.dumps(dict(self.extra))
        except TypeError as err:
            raise TypeError(f"ReferenceProvenance.extra must be JSON-serialisable: {err}") from None


class ReferenceTransitions:
    """A replay buffer of reference transitions (phi(s), phi(s')) with its projection spec and provenance.

    Args:
        projection_spec: the :attr:`transforms.StateProjection.spec` the data was projected with.
        provenance: where the data came from.

    Keyword Args:
        max_size: capacity of the in-memory buffer that :meth:`extend` fills.
    """

    def __init__(
        self,
        projection_spec: Mapping[str, Any],
        provenance: ReferenceProvenance,
        *,
        max_size: int,
    ) -> None:
        if not isinstance(provenance, ReferenceProvenance):
            raise TypeError(f"provenance must be a ReferenceProvenance, got {type(provenance).__name__}")
        if max_size <= 0:
            raise ValueError(f"max_size must be positive, got {max_size}")
        self.projection_spec = normalize_projection_spec(projection_spec)
        self.provenance = provenance
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(max_size), sampler=RandomSampler())

    @property
    def state_dim(self) -> int:
        """Length of phi(s)."""
        return int(self.projection_spec["out_size"])

    def __len__(self) -> int:
        return len(self.buffer)

    def extend(
        self,
        data: TensorDictBase,
        *,
        state_key: NestedKey = STATE_KEY,
        next_state_key: NestedKey = NEXT_STATE_KEY,
    ) -> None:
        """Adds the transitions of ``data`` (any batch shape, e.g. a ``[num_envs, T]`` rollout), as float32."""
        states = _get_checked(data, state_key, self.state_dim, "reference data")
        next_states = _get_checked(data, next_state_key, self.state_dim, "reference data")
        if states.shape != next_states.shape:
            raise ValueError(
                f"reference data: {unravel_key(state_key)!r} has shape {tuple(states.shape)} but "
                f"{unravel_key(next_state_key)!r} has {tuple(next_states.shape)}"
            )
        pairs = TensorDict(
            {STATE_KEY: states.reshape(-1, self.state_dim), NEXT_STATE_KEY: next_states.reshape(-1, self.state_dim)},
            batch_size=[states[..., 0].numel()],
        )
        self.buffer.extend(pairs.float())

    def sample(self, batch_size: int) -> TensorDictBase:
        """A random minibatch with ``amp_state`` and ``("next", "amp_state")`` entries."""
        if len(self) == 0:
            raise RuntimeError("ReferenceTransitions is empty: extend it or load stored data first")
        return self.buffer.sample(batch_size).select(STATE_KEY, NEXT_STATE_KEY)

    def transitions(self) -> TensorDictBase:
        """Every stored transition (memory-mapped after :meth:`load`)."""
        return self.buffer.storage[: len(self)].select(STATE_KEY, NEXT_STATE_KEY)

    def all_states(self) -> torch.Tensor:
        """phi(s) and phi(s') of every transition stacked, shape ``(2 N, state_dim)`` (normaliser fitting)."""
        data = self.transitions()
        return torch.cat([data.get(STATE_KEY), data.get(NEXT_STATE_KEY)], dim=0)

    def save(self, path: str | Path) -> Path:
        """Writes the transitions (memory-mapped TensorDict) and ``metadata.json`` into directory ``path``."""
        if len(self) == 0:
            raise RuntimeError("refusing to save an empty ReferenceTransitions")
        path = Path(path)
        if (path / _METADATA_FILE).exists():
            raise FileExistsError(f"{path} already holds reference transitions; choose a new directory")
        path.mkdir(parents=True, exist_ok=True)
        # copy_existing: data loaded memory-mapped from elsewhere is copied into the new directory.
        self.transitions().memmap(path / _DATA_DIR, copy_existing=True)
        metadata = {
            "format": _FORMAT,
            "num_transitions": len(self),
            "projection_spec": self.projection_spec,
            "provenance": {**asdict(self.provenance), "extra": dict(self.provenance.extra)},
        }
        (path / _METADATA_FILE).write_text(json.dumps(metadata, indent=2))
        return path

    @classmethod
    def load(cls, path: str | Path, *, expected_spec: Mapping[str, Any] | None = None) -> "ReferenceTransitions":
        """Loads data written by :meth:`save`, memory-mapped; checks it against ``expected_spec`` if given."""
        path = Path(path)
        metadata_file = path / _METADATA_FILE
        if not metadata_file.is_file():
            raise FileNotFoundError(f"no {_METADATA_FILE} in {path}: not a saved ReferenceTransitions directory")
        metadata = json.loads(metadata_file.read_text())
        if metadata.get("format") != _FORMAT:
            raise ValueError(f"{metadata_file}: format {metadata.get('format')!r}, expected {_FORMAT!r}")
        for entry in ("projection_spec", "provenance", "num_transitions"):
            if entry not in metadata:
                raise KeyError(f"{metadata_file} has no {entry!r} entry")
        if expected_spec is not None:
            check_projection_spec(expected_spec, metadata["projection_spec"], context=f"stored data {path}")
        data = TensorDict.load_memmap(path / _DATA_DIR)
        state_dim = int(metadata["projection_spec"]["out_size"])
        for key in (STATE_KEY, NEXT_STATE_KEY):
            _get_checked(data, key, state_dim, f"stored data {path}")
        if data.batch_size[0] != metadata["num_transitions"]:
            raise ValueError(
                f"{path}: metadata says {metadata['num_transitions']} transitions, data holds {data.batch_size[0]}"
            )
        provenance = ReferenceProvenance(**metadata["provenance"])
        reference = cls.__new__(cls)
        reference.projection_spec = normalize_projection_spec(metadata["projection_spec"])
        reference.provenance = provenance
        # TensorStorage over the memory-mapped TensorDict samples from the files without copying them.
        reference.buffer = TensorDictReplayBuffer(storage=TensorStorage(data), sampler=RandomSampler())
        return reference

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_transitions={len(self)}, state_dim={self.state_dim}, "
            f"source_policy={self.provenance.source_policy!r}, env={self.provenance.env!r})"
        )


def _get_checked(data: TensorDictBase, key: NestedKey, state_dim: int, what: str) -> torch.Tensor:
    """``data[key]``, with a KeyError/ValueError naming ``key`` if it is missing or not ``(..., state_dim)``."""
    value = data.get(key, None)
    if value is None:
        raise KeyError(
            f"{what} has no entry {unravel_key(key)!r} (keys: {sorted(data.keys(True, True), key=str)})"
        )
    if value.ndim == 0 or value.shape[-1] != state_dim:
        raise ValueError(
            f"{what}: {unravel_key(key)!r} has shape {tuple(value.shape)}, expected (..., {state_dim}) "
            "from the projection spec"
        )
    return value
