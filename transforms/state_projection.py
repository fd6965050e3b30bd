"""The AMP state projection phi(s) as a TorchRL :class:`~torchrl.envs.Transform`.

Partial AMP trains its discriminator on projected transitions (phi(s), phi(s')), where phi keeps
only the locomotion-relevant part of the state (base angular velocity and leg joint positions and
velocities); full AMP keeps the whole proprioceptive state. :class:`StateProjection` builds phi from
chosen tensordict entries and index selections, writes it under ``out_key`` for the observation
and for the next observation, and records a JSON-friendly :attr:`StateProjection.spec` so stored
reference data can be checked against the projection a discriminator was built for.

This module depends on torch, tensordict and torchrl only (no MuJoCo, no ``pamp``), so the
transform can be reused by any TorchRL project.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

__all__ = ["AMPStateLayout", "StateProjection"]

# Sizes of the fixed-size physical quantities of the presets.
_VECTOR3_AXES = ("x", "y", "z")
_QUATERNION_AXES = ("w", "x", "y", "z")  # pamp.tasks.observation_layout orders quaternions (w, x, y, z)


def _key_to_json(key: NestedKey) -> list[str]:
    """A nested key as a JSON list of strings (``"a"`` -> ``["a"]``)."""
    key = unravel_key(key)
    return [key] if isinstance(key, str) else list(key)


def _distinct_keys(*keys: NestedKey) -> tuple[NestedKey, ...]:
    """The keys, unravelled; a preset reading one entry for two quantities is an error."""
    keys = tuple(unravel_key(k) for k in keys)
    repeated = sorted({k for k in keys if keys.count(k) > 1}, key=str)
    if repeated:
        raise ValueError(f"AMPStateLayout uses the keys {repeated} for more than one quantity")
    return keys


@dataclass(frozen=True)
class AMPStateLayout:
    """Where an env writes the quantities the AMP projection presets read, and its joint names.

    Every ``*_key`` names a tensordict entry whose last dimension holds that quantity (joint
    positions relative to the default pose, in ``joint_names`` order). ``leg_joint_names`` must be
    a subset of ``joint_names``; the partial preset looks leg joints up by name.
    """

    base_ang_vel_key: NestedKey
    projected_gravity_key: NestedKey
    joint_pos_key: NestedKey
    joint_vel_key: NestedKey
    ee_pos_key: NestedKey
    ee_quat_key: NestedKey
    joint_names: tuple[str, ...]
    leg_joint_names: tuple[str, ...]

    def __post_init__(self) -> None:
        for field_name in (
            "base_ang_vel_key",
            "projected_gravity_key",
            "joint_pos_key",
            "joint_vel_key",
            "ee_pos_key",
            "ee_quat_key",
        ):
            key = getattr(self, field_name)
            if not isinstance(key, (str, tuple)):
                raise TypeError(f"AMPStateLayout.{field_name} must be a NestedKey (str or tuple), got {key!r}")
            object.__setattr__(self, field_name, unravel_key(key))
        for field_name in ("joint_names", "leg_joint_names"):
            names = tuple(getattr(self, field_name))
            if not all(isinstance(n, str) for n in names):
                raise TypeError(f"AMPStateLayout.{field_name} must hold strings, got {names!r}")
            duplicates = sorted({n for n in names if names.count(n) > 1})
            if duplicates:
                raise ValueError(f"AMPStateLayout.{field_name} has duplicate names {duplicates}")
            object.__setattr__(self, field_name, names)
        if not self.joint_names:
            raise ValueError("AMPStateLayout.joint_names is empty")
        unknown = [n for n in self.leg_joint_names if n not in self.joint_names]
        if unknown:
            raise ValueError(f"AMPStateLayout.leg_joint_names {unknown} are not in joint_names {self.joint_names}")

    @property
    def leg_joint_indices(self) -> tuple[int, ...]:
        """Positions of ``leg_joint_names`` inside ``joint_names``."""
        return tuple(self.joint_names.index(n) for n in self.leg_joint_names)


class StateProjection(Transform):
    """Concatenates index selections of several entries into the AMP state phi(s).

    Args:
        selections: ``{key: indices}`` in output order; ``indices`` is a sequence of positions along
            the entry's last dimension, or ``None`` for the whole entry.
        out_key: where phi(s) is written (and phi(s') under ``("next", *out_key)``).

    Keyword Args:
        in_sizes: last-dimension size of some entries. Needed to know the size of a ``None``
            selection before the transform has seen a spec or data; checked against both.
        entry_names: optional name of every output entry (recorded in :attr:`spec`, so data
            projected from differently named joints is told apart).

    Inside a :class:`~torchrl.envs.TransformedEnv` it runs on reset and step outputs (the root
    ``out_key`` of later steps then comes from TorchRL's ``step_mdp``). Called directly
    (``forward``, e.g. as a replay-buffer transform) it writes ``out_key`` and, when the tensordict
    has a ``"next"`` entry, ``("next", *out_key)``.

    Examples:
        >>> proj = StateProjection({("amp", "joint_pos"): [0, 1, 2], ("amp", "base_ang_vel"): None},
        ...                        out_key="amp_state", in_sizes={("amp", "base_ang_vel"): 3})
        >>> proj.spec["out_size"]
        6
    """

    def __init__(
        self,
        selections: Mapping[NestedKey, Sequence[int] | None],
        out_key: NestedKey = "amp_state",
        *,
        in_sizes: Mapping[NestedKey, int] | None = None,
        entry_names: Sequence[str] | None = None,
    ) -> None:
        if not isinstance(selections, Mapping) or not selections:
            raise ValueError(f"selections must be a non-empty mapping {{key: indices | None}}, got {selections!r}")
        keys: list[NestedKey] = []
        indices: list[tuple[int, ...] | None] = []
        for key, selection in selections.items():
            key = unravel_key(key)
            if key in keys:
                raise ValueError(f"key {key!r} appears twice in selections")
            keys.append(key)
            indices.append(self._validate_indices(key, selection))
        out_key = unravel_key(out_key)
        if out_key in keys:
            raise ValueError(f"out_key {out_key!r} is also an input key")
        super().__init__(in_keys=keys, out_keys=[out_key])
        self._indices = indices
        self._in_sizes: list[int | None] = [None] * len(keys)
        for key, size in (in_sizes or {}).items():
            key = unravel_key(key)
            if key not in keys:
                raise KeyError(f"in_sizes names {key!r}, which is not a selected key {keys}")
            self._resolve_size(keys.index(key), int(size), source="in_sizes")
        self._entry_names = None if entry_names is None else tuple(entry_names)
        if self._entry_names is not None and self._is_resolved():
            self._check_entry_names()

    # ------------------------------------------------------------------ presets

    @classmethod
    def partial(cls, layout: AMPStateLayout, out_key: NestedKey = "amp_state") -> "StateProjection":
        """Partial AMP state: base angular velocity (3), leg joint positions and leg joint velocities."""
        legs = list(layout.leg_joint_indices)
        num_joints = len(layout.joint_names)
        keys = _distinct_keys(layout.base_ang_vel_key, layout.joint_pos_key, layout.joint_vel_key)
        return cls(
            dict(zip(keys, (None, legs, legs))),
            out_key,
            in_sizes=dict(zip(keys, (3, num_joints, num_joints))),
            entry_names=[f"base_ang_vel.{a}" for a in _VECTOR3_AXES]
            + [f"{n}.pos" for n in layout.leg_joint_names]
            + [f"{n}.vel" for n in layout.leg_joint_names],
        )

    @classmethod
    def full(cls, layout: AMPStateLayout, out_key: NestedKey = "amp_state") -> "StateProjection":
        """Full AMP state: base ang. vel., projected gravity, all joint pos./vel., EE position and quaternion."""
        num_joints = len(layout.joint_names)
        keys = _distinct_keys(
            layout.base_ang_vel_key,
            layout.projected_gravity_key,
            layout.joint_pos_key,
            layout.joint_vel_key,
            layout.ee_pos_key,
            layout.ee_quat_key,
        )
        sizes = dict(zip(keys, (3, 3, num_joints, num_joints, 3, 4)))
        return cls(
            {key: None for key in sizes},
            out_key,
            in_sizes=sizes,
            entry_names=[f"base_ang_vel.{a}" for a in _VECTOR3_AXES]
            + [f"projected_gravity.{a}" for a in _VECTOR3_AXES]
            + [f"{n}.pos" for n in layout.joint_names]
            + [f"{n}.vel" for n in layout.joint_names]
            + [f"ee_pos.{a}" for a in _VECTOR3_AXES]
            + [f"ee_quat.{a}" for a in _QUATERNION_AXES],
        )

    # ------------------------------------------------------------------ description

    @property
    def out_key(self) -> NestedKey:
        """Key of phi(s)."""
        return self.out_keys[0]

    @property
    def out_size(self) -> int:
        """Length of phi(s); needs every ``None`` selection's size to be known."""
        self._require_resolved()
        return sum(len(i) if i is not None else s for i, s in zip(self._indices, self._in_sizes))

    @property
    def spec(self) -> dict[str, Any]:
        """JSON-friendly description ``{"keys", "indices", "entry_names", "out_size"}``.

        ``indices`` are explicit (a ``None`` selection is written as ``range(in_size)``), so two
        projections that pick the same entries have equal specs.
        """
        self._require_resolved()
        return {
            "keys": [_key_to_json(k) for k in self.in_keys],
            "indices": [list(i) if i is not None else list(range(s)) for i, s in zip(self._indices, self._in_sizes)],
            "entry_names": None if self._entry_names is None else list(self._entry_names),
            "out_size": self.out_size,
        }

    # ------------------------------------------------------------------ transform API

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_key, self._project(next_tensordict))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes phi(s) at the root and, if ``"next"`` is present, phi(s') under ``"next"``."""
        self._call(tensordict)
        next_tensordict = tensordict.get("next", None)
        if next_tensordict is not None:
            self._call(next_tensordict)
        return tensordict

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        """Adds an :class:`~torchrl.data.Unbounded` float spec of size :attr:`out_size` at ``out_key``."""
        if not isinstance(observation_spec, Composite):
            raise TypeError(
                f"StateProjection needs a Composite observation spec, got {type(observation_spec).__name__}"
            )
        leading_shape = None
        dtypes = []
        device = None
        for position, key in enumerate(self.in_keys):
            try:
                leaf = observation_spec[key]
            except KeyError:
                raise KeyError(
                    f"StateProjection: key {key!r} is not in the observation spec "
                    f"(available: {sorted(observation_spec.keys(True, True), key=str)})"
                ) from None
            if not leaf.shape:
                raise ValueError(f"StateProjection: observation spec of {key!r} is a scalar; need a vector entry")
            self._check_size(position, leaf.shape[-1], source="observation spec")
            if leading_shape is None:
                leading_shape, device = leaf.shape[:-1], leaf.device
            elif leaf.shape[:-1] != leading_shape:
                raise ValueError(
                    f"StateProjection: {key!r} has leading shape {tuple(leaf.shape[:-1])}, "
                    f"but {self.in_keys[0]!r} has {tuple(leading_shape)}"
                )
            dtypes.append(leaf.dtype)
        observation_spec[self.out_key] = Unbounded(
            shape=(*leading_shape, self.out_size), dtype=self._out_dtype(dtypes), device=device
        )
        return observation_spec

    def __repr__(self) -> str:
        sizes = self.out_size if self._is_resolved() else "unresolved"
        return f"{type(self).__name__}(in_keys={self.in_keys}, out_key={self.out_key!r}, out_size={sizes})"

    # ------------------------------------------------------------------ internals

    @staticmethod
    def _validate_indices(key: NestedKey, selection: Sequence[int] | None) -> tuple[int, ...] | None:
        if selection is None:
            return None
        if isinstance(selection, (str, bytes)) or not isinstance(selection, Sequence):
            raise TypeError(f"selection of {key!r} must be a sequence of ints or None, got {selection!r}")
        indices = tuple(selection)
        if not indices:
            raise ValueError(f"selection of {key!r} is empty")
        for i in indices:
            if isinstance(i, bool) or not isinstance(i, int):
                raise TypeError(f"selection of {key!r} holds {i!r}, not an int")
            if i < 0:
                raise ValueError(f"selection of {key!r} holds the negative index {i}; use explicit positions")
        if len(set(indices)) != len(indices):
            raise ValueError(f"selection of {key!r} repeats indices: {list(indices)}")
        return indices

    def _resolve_size(self, position: int, size: int, *, source: str) -> None:
        key = self.in_keys[position]
        if size <= 0:
            raise ValueError(f"{source}: size of {key!r} must be positive, got {size}")
        indices = self._indices[position]
        if indices is not None and max(indices) >= size:
            raise ValueError(f"{source}: {key!r} has size {size}, but its selection asks for index {max(indices)}")
        self._in_sizes[position] = size

    def _check_size(self, position: int, size: int, *, source: str) -> None:
        known = self._in_sizes[position]
        if known is None:
            self._resolve_size(position, size, source=source)
            if self._entry_names is not None and self._is_resolved():
                self._check_entry_names()
        elif known != size:
            raise ValueError(f"{source}: {self.in_keys[position]!r} has size {size}, expected {known}")

    def _is_resolved(self) -> bool:
        return all(i is not None or s is not None for i, s in zip(self._indices, self._in_sizes))

    def _require_resolved(self) -> None:
        for key, indices, size in zip(self.in_keys, self._indices, self._in_sizes):
            if indices is None and size is None:
                raise RuntimeError(
                    f"StateProjection: the size of the whole-entry selection {key!r} is not known yet; "
                    "pass in_sizes, append the transform to an env, or run it on data first"
                )

    def _check_entry_names(self) -> None:
        if len(self._entry_names) != self.out_size:
            raise ValueError(f"entry_names has {len(self._entry_names)} names for {self.out_size} projected entries")

    @staticmethod
    def _out_dtype(dtypes: Sequence[torch.dtype]) -> torch.dtype:
        dtype = dtypes[0]
        for other in dtypes[1:]:
            dtype = torch.promote_types(dtype, other)
        return dtype if dtype.is_floating_point else torch.get_default_dtype()

    def _project(self, tensordict: TensorDictBase) -> torch.Tensor:
        parts = []
        for position, (key, indices) in enumerate(zip(self.in_keys, self._indices)):
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(f"StateProjection: key {key!r} not found in tensordict with keys "
                               f"{sorted(tensordict.keys(True, True), key=str)}")
            if value.ndim == 0:
                raise ValueError(f"StateProjection: {key!r} is a scalar; need a vector entry")
            self._check_size(position, value.shape[-1], source="data")
            if indices is not None:
                value = value[..., list(indices)]
            parts.append(value)
        leading = parts[0].shape[:-1]
        for key, part in zip(self.in_keys, parts):
            if part.shape[:-1] != leading:
                raise ValueError(
                    f"StateProjection: {key!r} has leading shape {tuple(part.shape[:-1])}, "
                    f"but {self.in_keys[0]!r} has {tuple(leading)}"
                )
        return torch.cat(parts, dim=-1).to(self._out_dtype([p.dtype for p in parts]))
