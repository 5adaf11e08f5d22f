"""The episodic memory (dexvla.models.memory): bank bookkeeping, consolidation, masking, gradients, learning."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
import torch.nn.functional as F

from dexvla.models.memory import EpisodicMemory, MemoryBank, MemoryConfig, MemoryRetrieval

D, K = 8, 2


def small_config(**overrides: object) -> MemoryConfig:
    return MemoryConfig(**{"dim": D, "per_tokens": K, "mem_length": 4, "heads": 2, **overrides})


def fill(bank: MemoryBank, cogs: torch.Tensor, pers: torch.Tensor, ts: torch.Tensor) -> None:
    """Add steps ``cogs`` [T, B, D], ``pers`` [T, B, K, D], ``ts`` [T, B] to ``bank`` in order."""
    for cog, per, t in zip(cogs, pers, ts, strict=True):
        bank.add(cog, per, t)


def random_steps(steps: int, batch: int, dim: int = D, per_tokens: int = K,
                 generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    cogs = torch.randn(steps, batch, dim, generator=generator)
    pers = torch.randn(steps, batch, per_tokens, dim, generator=generator)
    ts = torch.arange(steps, dtype=torch.float32)[:, None].expand(steps, batch)
    return cogs, pers, ts


@pytest.fixture
def one_thread() -> Iterator[None]:
    """Tiny ops run fastest (and steadiest on a shared machine) on one CPU thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_config_rejects_unknown_variants() -> None:
    with pytest.raises(ValueError, match="fusion"):
        small_config(fusion="concat")
    with pytest.raises(ValueError, match="consolidate"):
        small_config(consolidate="lru")
    with pytest.raises(ValueError, match="heads"):
        small_config(heads=3)


def test_reset_empties() -> None:
    bank = MemoryBank(small_config(), batch_size=2)
    fill(bank, *random_steps(3, 2))
    assert len(bank) == 3
    bank.reset(5, dtype=torch.float64)
    assert len(bank) == 0 and bank.capacity == 0 and bank.batch_size == 5
    assert bank.lengths().tolist() == [0] * 5
    assert bank.cog.shape == (5, 0, D) and bank.per.shape == (5, 0, K, D) and bank.cog.dtype == torch.float64


def test_add_checks_shapes() -> None:
    bank = MemoryBank(small_config(), batch_size=2)
    with pytest.raises(ValueError, match="reset"):
        bank.add(torch.zeros(3, D), torch.zeros(3, K, D), torch.zeros(3))


@pytest.mark.parametrize("consolidate", ["tome", "fifo"])
def test_grows_to_mem_length_then_stays(consolidate: str) -> None:
    bank = MemoryBank(small_config(mem_length=3, consolidate=consolidate), batch_size=2)
    sizes = []
    for cog, per, t in zip(*random_steps(6, 2), strict=True):
        bank.add(cog, per, t)
        sizes.append(len(bank))
        assert bank.capacity == len(bank) and bank.lengths().tolist() == [len(bank)] * 2
    assert sizes == [1, 2, 3, 3, 3, 3]
    assert bank.valid.all()


def test_tome_merges_most_similar_adjacent_pair() -> None:
    e = torch.eye(4)
    row0 = [e[0], e[1], e[1] + 0.1 * e[2], e[0]]  # (1, 2) most similar adjacent; 0 and 3 equal but apart
    row1 = [e[2], e[2] + 0.1 * e[3], e[0], e[1]]  # (0, 1) most similar
    cogs = torch.stack([torch.stack(pair) for pair in zip(row0, row1, strict=True)])  # [4, 2, 4]
    pers = torch.randn(4, 2, 1, 4)
    ts = torch.tensor([[0.0, 10.0], [1.0, 11.0], [2.0, 12.0], [3.0, 13.0]])
    bank = MemoryBank(MemoryConfig(dim=4, per_tokens=1, mem_length=3, heads=1, consolidate="tome"), batch_size=2)
    fill(bank, cogs[:3], pers[:3], ts[:3])
    torch.testing.assert_close(bank.cog, cogs[:3].transpose(0, 1))  # nothing merged while it fits
    bank.add(cogs[3], pers[3], ts[3])

    assert bank.lengths().tolist() == [3, 3]
    torch.testing.assert_close(bank.cog[0], torch.stack([row0[0], (row0[1] + row0[2]) / 2, row0[3]]))
    torch.testing.assert_close(bank.per[0], torch.stack([pers[0, 0], (pers[1, 0] + pers[2, 0]) / 2, pers[3, 0]]))
    torch.testing.assert_close(bank.cog[1], torch.stack([(row1[0] + row1[1]) / 2, row1[2], row1[3]]))
    torch.testing.assert_close(bank.per[1], torch.stack([(pers[0, 1] + pers[1, 1]) / 2, pers[2, 1], pers[3, 1]]))
    assert bank.timesteps.tolist() == [[0.0, 1.5, 3.0], [10.5, 12.0, 13.0]]  # merged entry: mean timestep


def test_fifo_drops_oldest() -> None:
    cogs, pers, ts = random_steps(5, 2)
    bank = MemoryBank(small_config(mem_length=3, consolidate="fifo"), batch_size=2)
    fill(bank, cogs, pers, ts)
    torch.testing.assert_close(bank.cog, cogs[2:].transpose(0, 1))
    torch.testing.assert_close(bank.per, pers[2:].transpose(0, 1))
    assert bank.timesteps.tolist() == [[2.0, 3.0, 4.0]] * 2


def test_reset_rows_clears_only_those_rows() -> None:
    cogs, pers, ts = random_steps(3, 2)
    bank = MemoryBank(small_config(), batch_size=2)
    fill(bank, cogs[:2], pers[:2], ts[:2])
    bank.reset_rows(torch.tensor([False, True]))
    assert bank.lengths().tolist() == [2, 0]
    bank.add(cogs[2], pers[2], ts[2])

    assert bank.lengths().tolist() == [3, 1] and len(bank) == 3
    assert bank.valid.tolist() == [[True, True, True], [True, False, False]]
    torch.testing.assert_close(bank.cog[0], cogs[:, 0])  # the kept row is untouched
    torch.testing.assert_close(bank.cog[1, 0], cogs[2, 1])  # the new episode starts at slot 0
    assert bank.timesteps[1].tolist() == [2.0, 0.0, 0.0]
    assert not bank.cog[1, 1:].any() and not bank.per[1, 1:].any()  # empty slots are zeros


@pytest.mark.parametrize("consolidate", ["tome", "fifo"])
def test_store_mask_adds_only_to_its_rows(consolidate: str) -> None:
    """Row 0 stores every step, row 1 every other: row 1 holds just its stored steps, through consolidation."""
    cogs, pers, ts = random_steps(7, 2)
    bank = MemoryBank(small_config(mem_length=3, consolidate=consolidate), batch_size=2)
    for i in range(7):
        bank.add(cogs[i], pers[i], ts[i], store=torch.tensor([True, i % 2 == 0]))
        assert not bank.cog[~bank.valid].any()  # what a row did not store is nowhere in it
    assert bank.lengths().tolist() == [3, 3]
    row1 = MemoryBank(small_config(mem_length=3, consolidate=consolidate), batch_size=1)
    fill(row1, cogs[::2, 1:], pers[::2, 1:], ts[::2, 1:])  # the same row alone, given only its stored steps
    torch.testing.assert_close(bank.cog[1], row1.cog[0])
    torch.testing.assert_close(bank.per[1], row1.per[0])
    assert bank.timesteps[1].tolist() == row1.timesteps[0].tolist()
    with pytest.raises(ValueError, match=r"store must have shape \(2,\)"):
        bank.add(cogs[0], pers[0], ts[0], store=torch.tensor([True]))


def test_timesteps_stay_float32_for_low_precision_tokens() -> None:
    bank = MemoryBank(small_config(), batch_size=1, dtype=torch.bfloat16)
    bank.add(torch.zeros(1, D, dtype=torch.bfloat16), torch.zeros(1, K, D, dtype=torch.bfloat16),
             torch.tensor([1001]))
    assert bank.cog.dtype == torch.bfloat16 and bank.timesteps.dtype == torch.float32
    assert bank.timesteps.tolist() == [[1001.0]]


def test_merged_entries_stay_differentiable() -> None:
    c0 = torch.randn(1, D, requires_grad=True)
    bank = MemoryBank(small_config(mem_length=1), batch_size=1)
    bank.add(c0, torch.zeros(1, K, D), torch.tensor([0.0]))
    bank.add(torch.randn(1, D), torch.zeros(1, K, D), torch.tensor([1.0]))
    bank.cog.sum().backward()
    torch.testing.assert_close(c0.grad, torch.full((1, D), 0.5))


def test_retrieval_respects_each_rows_mask() -> None:
    """Rows of lengths 3, 1 and 0 in one batch give what each gives alone; the empty row passes through."""
    torch.manual_seed(0)
    config = small_config()
    retrieval = MemoryRetrieval(config)
    cogs, pers, ts = random_steps(3, 3)
    bank = MemoryBank(config, batch_size=3)
    fill(bank, cogs[:2], pers[:2], ts[:2])
    bank.reset_rows(torch.tensor([False, True, True]))
    bank.add(cogs[2], pers[2], ts[2])
    bank.reset_rows(torch.tensor([False, False, True]))
    assert bank.lengths().tolist() == [3, 1, 0]

    cog, per = torch.randn(3, D), torch.randn(3, K, D)
    t = torch.full((3,), 3.0)
    fused_cog, fused_per = retrieval(cog, per, t, bank)

    alone = MemoryBank(config, batch_size=1)
    fill(alone, cogs[:, :1], pers[:, :1], ts[:, :1])
    expected = retrieval(cog[:1], per[:1], t[:1], alone)
    torch.testing.assert_close((fused_cog[:1], fused_per[:1]), expected)
    alone.reset(1)
    alone.add(cogs[2, 1:2], pers[2, 1:2], ts[2, 1:2])
    expected = retrieval(cog[1:2], per[1:2], t[1:2], alone)
    torch.testing.assert_close((fused_cog[1:2], fused_per[1:2]), expected)
    torch.testing.assert_close((fused_cog[2], fused_per[2]), (cog[2], per[2]), rtol=0, atol=0)
    assert not torch.allclose(fused_cog[:2], cog[:2])  # rows with memory do change


@pytest.mark.parametrize("fusion", ["gate", "add"])
def test_empty_bank_passes_tokens_through_without_nans(fusion: str) -> None:
    retrieval = MemoryRetrieval(small_config(fusion=fusion))
    cog = torch.randn(2, D, requires_grad=True)
    per = torch.randn(2, K, D, requires_grad=True)
    t = torch.zeros(2)
    bank = MemoryBank(small_config(), batch_size=2)  # no slots at all
    fused_cog, fused_per = retrieval(cog, per, t, bank)
    assert fused_cog is cog and fused_per is per

    fill(bank, *random_steps(2, 2))
    bank.reset_rows(torch.tensor([True, True]))  # slots, but none valid: a fully masked attention
    fused_cog, fused_per = retrieval(cog, per, t, bank)
    torch.testing.assert_close((fused_cog, fused_per), (cog, per), rtol=0, atol=0)
    (fused_cog.sum() + fused_per.sum()).backward()
    torch.testing.assert_close(cog.grad, torch.ones_like(cog))
    for parameter in retrieval.parameters():
        assert parameter.grad is None or torch.isfinite(parameter.grad).all()


def test_gate_starts_near_current_tokens() -> None:
    torch.manual_seed(0)
    config = small_config(dim=32, heads=4)
    retrieval = MemoryRetrieval(config)
    bank = MemoryBank(config, batch_size=4)
    fill(bank, *random_steps(3, 4, dim=32))
    cog, per = torch.randn(4, 32), torch.randn(4, K, 32)
    fused_cog, fused_per = retrieval(cog, per, torch.full((4,), 3.0), bank)
    assert (fused_cog - cog).norm() < 0.15 * cog.norm()
    assert (fused_per - per).norm() < 0.15 * per.norm()


def test_step_retrieves_then_stores_the_unfused_entry() -> None:
    memory = EpisodicMemory(small_config())
    memory.reset(2)
    cogs, pers, ts = random_steps(2, 2)
    torch.testing.assert_close(memory.step(cogs[0], pers[0], ts[0]), (cogs[0], pers[0]))  # nothing to recall yet
    fused_cog, _ = memory.step(cogs[1], pers[1], ts[1])
    assert not torch.allclose(fused_cog, cogs[1])
    torch.testing.assert_close(memory.bank.cog, cogs.transpose(0, 1))
    memory.reset_rows(torch.tensor([True, False]))
    assert memory.bank.lengths().tolist() == [0, 2]


def test_gradients_flow_to_parameters_and_earlier_tokens_and_detach_cuts_them() -> None:
    torch.manual_seed(0)
    memory = EpisodicMemory(small_config())
    memory.reset(2)
    cogs, pers, ts = random_steps(3, 2)
    c0, p0 = cogs[0].clone().requires_grad_(), pers[0].clone().requires_grad_()
    memory.step(c0, p0, ts[0])
    fused_cog, fused_per = memory.step(cogs[1], pers[1], ts[1])
    (fused_cog.square().sum() + fused_per.square().sum()).backward()
    assert c0.grad is not None and c0.grad.abs().sum() > 0
    assert p0.grad is not None and p0.grad.abs().sum() > 0
    for name, parameter in memory.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name

    memory.detach()
    c0.grad = p0.grad = None
    fused_cog, fused_per = memory.step(cogs[2], pers[2], ts[2])
    (fused_cog.square().sum() + fused_per.square().sum()).backward()
    assert c0.grad is None and p0.grad is None


@pytest.mark.parametrize("use_timestep_pe", [True, False])
def test_timestep_encoding_uses_entry_ages(use_timestep_pe: bool) -> None:
    torch.manual_seed(0)
    config = small_config(use_timestep_pe=use_timestep_pe)
    retrieval = MemoryRetrieval(config)
    cogs, pers, _ = random_steps(3, 1)
    cog, per = torch.randn(1, D), torch.randn(1, K, D)

    def fused(entry_ts: list[float], now: float) -> torch.Tensor:
        bank = MemoryBank(config, batch_size=1)
        fill(bank, cogs, pers, torch.tensor(entry_ts)[:, None])
        return torch.cat([part.flatten() for part in retrieval(cog, per, torch.tensor([now]), bank)])

    reference = fused([0.0, 1.0, 2.0], 3.0)
    torch.testing.assert_close(fused([100.0, 101.0, 102.0], 103.0), reference)  # same ages, same output
    spread = fused([0.0, 4.0, 9.0], 10.0)
    assert torch.allclose(spread, reference) != use_timestep_pe


def test_retrieval_learns_to_recall_the_first_frame(one_thread: None) -> None:
    """Toy recall: at step 3, output the cognitive token of step 0, which only the memory has seen.

    Trained with the episode's own memory the loss falls > 5x. The same training with the memory of
    another episode cannot do better than predicting the mean (MSE ~1 for unit-variance targets).
    """
    dim, batch, frames = 32, 32, 4
    config = MemoryConfig(dim=dim, per_tokens=K, mem_length=8, heads=4)

    def train(own_memory: bool) -> tuple[float, float]:
        torch.manual_seed(0)
        memory = EpisodicMemory(config)
        optimizer = torch.optim.Adam(memory.parameters(), lr=5e-3)
        generator = torch.Generator().manual_seed(1)
        held_out = random_steps(frames, batch, dim, generator=generator)

        def loss(cogs: torch.Tensor, pers: torch.Tensor, ts: torch.Tensor) -> torch.Tensor:
            memory.reset(batch)
            history = (cogs, pers) if own_memory else (cogs.roll(1, dims=1), pers.roll(1, dims=1))
            fill(memory.bank, history[0][:-1], history[1][:-1], ts[:-1])
            fused_cog, _ = memory.step(cogs[-1], pers[-1], ts[-1])
            return F.mse_loss(fused_cog, cogs[0])

        with torch.no_grad():
            before = loss(*held_out).item()
        for _ in range(300):
            optimizer.zero_grad()
            loss(*random_steps(frames, batch, dim, generator=generator)).backward()
            optimizer.step()
        with torch.no_grad():
            return before, loss(*held_out).item()

    before, after = train(own_memory=True)
    before_other, after_other = train(own_memory=False)
    assert before > 1.5 and before_other > 1.5
    assert after < before / 5, (before, after)
    assert after_other > 0.8, (before_other, after_other)
