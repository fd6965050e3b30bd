"""Tests of losses.ReferenceTransitions: disk round trip, memory mapping, spec checks, sampling."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from losses import AMPDiscriminator, PartialAMPLoss, ReferenceProvenance, ReferenceTransitions, check_projection_spec
from transforms import StateProjection

PROVENANCE = ReferenceProvenance("stage1_policy.pt", "toy-env-v0", 40, extra={"seed": 3, "terrain": "flat"})


def projected_rollout(projection: StateProjection, batch=(4, 10)) -> TensorDict:
    generator = torch.Generator().manual_seed(0)
    raw = TensorDict({"obs": torch.randn(*batch, 3, generator=generator),
                      "next": {"obs": torch.randn(*batch, 3, generator=generator)}}, list(batch))
    return projection(raw)


@pytest.fixture
def projection():
    return StateProjection({"obs": [0, 2]}, entry_names=["height", "speed"])


@pytest.fixture
def filled(projection):
    reference = ReferenceTransitions(projection.spec, PROVENANCE, max_size=100)
    rollout = projected_rollout(projection)
    reference.extend(rollout)
    return reference, rollout


def test_save_load_round_trip_is_exact_and_memory_mapped(tmp_path, projection, filled):
    reference, rollout = filled
    assert len(reference) == 40
    reference.save(tmp_path / "ref")
    loaded = ReferenceTransitions.load(tmp_path / "ref", expected_spec=projection.spec)
    assert len(loaded) == 40 and loaded.state_dim == 2
    assert loaded.provenance == PROVENANCE
    assert loaded.projection_spec == projection.spec
    stored = loaded.transitions()
    assert isinstance(stored["amp_state"], MemoryMappedTensor)
    torch.testing.assert_close(stored["amp_state"], rollout["amp_state"].reshape(-1, 2), rtol=0, atol=0)
    torch.testing.assert_close(stored["next", "amp_state"], rollout["next", "amp_state"].reshape(-1, 2), rtol=0, atol=0)
    metadata = json.loads((tmp_path / "ref" / "metadata.json").read_text())
    assert metadata["provenance"] == {"source_policy": "stage1_policy.pt", "env": "toy-env-v0", "num_steps": 40,
                                      "extra": {"seed": 3, "terrain": "flat"}}
    assert metadata["num_transitions"] == 40


def test_loading_with_another_projection_names_both_specs(tmp_path, projection, filled):
    reference, _ = filled
    reference.save(tmp_path / "ref")
    other = StateProjection({"obs": [0, 1]}, entry_names=["height", "speed"])
    with pytest.raises(ValueError, match="projection spec mismatch") as error:
        ReferenceTransitions.load(tmp_path / "ref", expected_spec=other.spec)
    message = str(error.value)
    assert json.dumps(other.spec) in message and json.dumps(projection.spec) in message


def test_fitting_a_discriminator_on_mismatched_reference_is_an_error(projection, filled):
    reference, _ = filled
    other = StateProjection({"obs": [1, 2]})
    discriminator = AMPDiscriminator(2, hidden_sizes=(4,), projection_spec=other.spec)
    with pytest.raises(ValueError, match="fit_normalizer"):
        discriminator.fit_normalizer(reference)
    matching = AMPDiscriminator(2, hidden_sizes=(4,), projection_spec=projection.spec)
    matching.fit_normalizer(reference)
    states = torch.cat([reference.transitions()["amp_state"], reference.transitions()["next", "amp_state"]])
    torch.testing.assert_close(matching.normalizer_mean, states.mean(0))


def test_samples_are_stored_pairs_and_feed_the_loss(tmp_path, projection, filled):
    reference, _ = filled
    reference.save(tmp_path / "ref")
    loaded = ReferenceTransitions.load(tmp_path / "ref")
    torch.manual_seed(0)
    sample = loaded.sample(16)
    assert sample.batch_size == (16,)
    assert set(sample.keys(True, True)) == {"amp_state", ("next", "amp_state")}
    stored = loaded.transitions()
    pairs = torch.cat([stored["amp_state"], stored["next", "amp_state"]], -1)
    for row in torch.cat([sample["amp_state"], sample["next", "amp_state"]], -1):
        assert (pairs == row).all(-1).any()  # every sampled (s, s') is a stored transition
    discriminator = AMPDiscriminator(2, hidden_sizes=(4,), projection_spec=projection.spec)
    discriminator.fit_normalizer(loaded)
    batch = loaded.sample(16).clone()
    batch.set("reference", loaded.sample(16))
    assert torch.isfinite(PartialAMPLoss(discriminator)(batch)["loss_discriminator"])


def test_reference_data_without_expected_keys_is_named(projection):
    reference = ReferenceTransitions(projection.spec, PROVENANCE, max_size=10)
    with pytest.raises(KeyError, match=r"\('next', 'amp_state'\)"):
        reference.extend(TensorDict({"amp_state": torch.zeros(3, 2)}, [3]))
    with pytest.raises(ValueError, match="'amp_state'.*\\(3, 5\\).*2"):
        reference.extend(TensorDict({"amp_state": torch.zeros(3, 5), "next": {"amp_state": torch.zeros(3, 5)}}, [3]))
    custom = TensorDict({"phi": torch.ones(3, 2), "phi_next": torch.ones(3, 2)}, [3])
    reference.extend(custom, state_key="phi", next_state_key="phi_next")
    assert len(reference) == 3


def test_stored_data_without_expected_keys_is_named(tmp_path, projection, filled):
    reference, _ = filled
    reference.save(tmp_path / "ref")
    data = TensorDict.load_memmap(tmp_path / "ref" / "transitions")
    data.exclude(("next", "amp_state")).memmap(tmp_path / "broken" / "transitions", copy_existing=True)
    (tmp_path / "broken" / "metadata.json").write_text((tmp_path / "ref" / "metadata.json").read_text())
    with pytest.raises(KeyError, match=r"\('next', 'amp_state'\)"):
        ReferenceTransitions.load(tmp_path / "broken")


def test_save_and_load_guard_against_misuse(tmp_path, projection, filled):
    reference, _ = filled
    with pytest.raises(RuntimeError, match="empty"):
        ReferenceTransitions(projection.spec, PROVENANCE, max_size=5).save(tmp_path / "empty")
    reference.save(tmp_path / "ref")
    with pytest.raises(FileExistsError):
        reference.save(tmp_path / "ref")
    # A loaded (memory-mapped) set can be saved again elsewhere, e.g. to add provenance.
    copy = ReferenceTransitions.load(tmp_path / "ref").save(tmp_path / "copy")
    torch.testing.assert_close(ReferenceTransitions.load(copy).transitions()["amp_state"],
                               reference.transitions()["amp_state"])
    with pytest.raises(FileNotFoundError, match="metadata.json"):
        ReferenceTransitions.load(tmp_path)
    with pytest.raises(RuntimeError, match="empty"):
        ReferenceTransitions(projection.spec, PROVENANCE, max_size=5).sample(2)


def test_provenance_and_spec_validation():
    with pytest.raises(ValueError, match="num_steps"):
        ReferenceProvenance("p", "e", -1)
    with pytest.raises(TypeError, match="extra"):
        ReferenceProvenance("p", "e", 1, extra={"policy": object()})
    with pytest.raises(KeyError, match="out_size"):
        check_projection_spec({"keys": []}, {"keys": []})
    check_projection_spec({"keys": [("a", "b")], "out_size": 1}, {"keys": [["a", "b"]], "out_size": 1})  # tuple == list
