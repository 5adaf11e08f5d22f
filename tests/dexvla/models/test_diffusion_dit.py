"""Noise schedule, DDIM sampler (dexvla.models.diffusion) and the DiT action head (dexvla.models.dit).

All on CPU with tiny models; torch runs single-threaded here, which is much faster for tensors this small.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from dexvla.models.diffusion import NoiseSchedule, make_betas
from dexvla.models.dit import DIT_SIZES, TIMESTEP_FREQ_DIM, DiT, DiTConfig, dit_config, timestep_embedding

B, T, A, C = 3, 8, 4, 6  # batch, horizon, action dim, condition dim


@pytest.fixture(autouse=True, scope="module")
def single_thread():
    """Tensors this small lose more to thread hand-offs than they gain (on a busy 2-core box, 10x and worse)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def seeded():
    """Every test starts from the same global RNG state, whatever ran before it (or on which xdist worker)."""
    torch.manual_seed(0)


def tiny_dit(**kw: object) -> DiT:
    return DiT(dit_config("tiny", action_dim=A, horizon=T, cond_dim=C, **kw))


def randomize(model: torch.nn.Module, skip: tuple[str, ...] = ()) -> None:
    """Overwrite every parameter (but those whose name contains a ``skip`` string) with N(0, 0.2), so that
    the zero-initialized layers stop hiding what the rest of the network does."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if not any(s in name for s in skip):
                p.normal_(0, 0.2)


def oracle(schedule: NoiseSchedule, x0: torch.Tensor):
    """A denoiser that knows the answer: the noise that makes ``x_t`` a noisy ``x0``."""
    def model_fn(x_t: torch.Tensor, t: torch.Tensor, drop_cond: torch.Tensor) -> torch.Tensor:
        a_bar = schedule.alphas_cumprod[t].view(-1, 1, 1)
        return (x_t - a_bar.sqrt() * x0) / (1 - a_bar).sqrt()
    return model_fn


# ---------------------------------------------------------------- schedule


@pytest.mark.parametrize("kind", ["squaredcos_cap_v2", "linear"])
def test_alphas_cumprod_decrease_in_unit_interval(kind):
    s = NoiseSchedule(100, kind)
    a_bar = s.alphas_cumprod
    assert a_bar.shape == (100,) and a_bar.dtype == torch.float32 and s.betas.dtype == torch.float32
    assert (a_bar[1:] < a_bar[:-1]).all()
    assert (a_bar > 0).all() and (a_bar <= 1).all()
    assert a_bar[0] > 0.999
    torch.testing.assert_close(a_bar, torch.cumprod(1 - make_betas(kind, 100), 0).float())


def test_schedule_endpoints():
    cos = NoiseSchedule(100).alphas_cumprod
    assert cos[-1] < 1e-5
    betas = NoiseSchedule(100, "linear").betas
    assert betas[0].item() == pytest.approx(1e-4) and betas[-1].item() == pytest.approx(0.02)
    with pytest.raises(ValueError):
        NoiseSchedule(100, "quadratic")


def test_schedule_stays_float32_when_the_model_is_cast():
    reference = NoiseSchedule(100).alphas_cumprod.clone()
    model = torch.nn.Sequential(torch.nn.Linear(2, 2), NoiseSchedule(100)).to(torch.bfloat16)
    assert model[0].weight.dtype == torch.bfloat16
    assert model[1].alphas_cumprod.dtype == torch.float32
    assert torch.equal(model[1].alphas_cumprod, reference)
    assert model[1].state_dict() == {}


def test_add_noise_statistics():
    s = NoiseSchedule(100)
    t = torch.tensor([0, 10, 50, 90, 99])
    gen = torch.Generator().manual_seed(0)
    noise = torch.randn(5, 64, 64, generator=gen)
    x_t = s.add_noise(torch.zeros(5, 64, 64), noise, t)
    torch.testing.assert_close(x_t.std(dim=(1, 2)), (1 - s.alphas_cumprod[t]).sqrt(), rtol=0.05, atol=1e-4)

    x0 = torch.rand(5, T, A, generator=gen) * 2 - 1
    torch.testing.assert_close(s.add_noise(x0, torch.zeros_like(x0), t),
                               s.alphas_cumprod[t].sqrt().view(-1, 1, 1) * x0)


def test_add_noise_under_autocast_keeps_float32():
    s = NoiseSchedule(100)
    x0, noise, t = torch.rand(B, T, A), torch.randn(B, T, A), torch.tensor([0, 1, 99])
    expected = s.add_noise(x0, noise, t)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        x_t = s.add_noise(x0, noise, t)
    assert x_t.dtype == torch.float32
    torch.testing.assert_close(x_t, expected, rtol=0, atol=0)


def test_sample_timesteps():
    s = NoiseSchedule(100)
    t = s.sample_timesteps(10_000, generator=torch.Generator().manual_seed(0))
    assert t.dtype == torch.long and t.shape == (10_000,)
    assert t.min() == 0 and t.max() == 99
    again = s.sample_timesteps(10_000, generator=torch.Generator().manual_seed(0))
    assert torch.equal(t, again)


def test_ddim_timesteps_trailing():
    s = NoiseSchedule(100)
    assert s.ddim_timesteps(10).tolist() == list(range(99, 0, -10))
    assert s.ddim_timesteps(100).tolist() == list(range(99, -1, -1))
    assert s.ddim_timesteps(3).tolist() == [99, 65, 32]
    for bad in (0, 101):
        with pytest.raises(ValueError):
            s.ddim_timesteps(bad)


# ---------------------------------------------------------------- DDIM


@pytest.mark.parametrize("kind", ["squaredcos_cap_v2", "linear"])
@pytest.mark.parametrize("steps", [2, 10, 100])
@pytest.mark.parametrize("eta", [0.0, 0.5])
def test_ddim_with_oracle_recovers_x0(kind, steps, eta):
    s = NoiseSchedule(100, kind)
    x0 = torch.rand(B, T, A, generator=torch.Generator().manual_seed(1)) * 1.8 - 0.9
    out = s.ddim_sample(oracle(s, x0), (B, T, A), steps=steps, eta=eta,
                        generator=torch.Generator().manual_seed(2))
    assert out.shape == (B, T, A) and out.dtype == torch.float32
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-4)


def test_ddim_clips_x0():
    s = NoiseSchedule(100)
    x0 = torch.full((B, T, A), 3.0)
    clipped = s.ddim_sample(oracle(s, x0), (B, T, A), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(clipped, torch.ones(B, T, A))
    free = s.ddim_sample(oracle(s, x0), (B, T, A), clip_x0=None, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(free, x0, rtol=0, atol=1e-4)


def test_ddim_determinism_and_model_calls():
    s = NoiseSchedule(100)
    calls: list[tuple[int, list[int], bool]] = []

    def model_fn(x_t, t, drop_cond):
        calls.append((len(x_t), t.unique().tolist(), bool(drop_cond.any())))
        return 0.3 * x_t  # any eps that depends on x_t, so the result depends on the starting noise

    def sample(seed: int, steps: int = 10) -> torch.Tensor:
        return s.ddim_sample(model_fn, (B, T, A), steps=steps, generator=torch.Generator().manual_seed(seed))

    first = sample(0)
    assert calls == [(B, [t], False) for t in s.ddim_timesteps(10).tolist()]
    assert torch.equal(first, sample(0))
    assert not torch.allclose(first, sample(1))
    for steps in (1, 4, 25):
        calls.clear()
        sample(0, steps)
        assert len(calls) == steps


def test_ddim_passes_dtype_to_model():
    s = NoiseSchedule(100)
    seen = []

    def model_fn(x_t, t, drop_cond):
        seen.append((x_t.dtype, t.dtype))
        return torch.zeros_like(x_t)

    out = s.ddim_sample(model_fn, (B, T, A), steps=3, dtype=torch.bfloat16)
    assert seen == [(torch.bfloat16, torch.long)] * 3 and out.dtype == torch.float32


def test_ddim_classifier_free_guidance():
    s, scale = NoiseSchedule(100), 2.5
    calls = []

    def eps_cond(x):
        return 0.3 * x + 0.1

    def eps_uncond(x):
        return -0.2 * x

    def guided_fn(x_t, t, drop_cond):
        calls.append(drop_cond.tolist())
        return torch.where(drop_cond.view(-1, 1, 1), eps_uncond(x_t), eps_cond(x_t))

    def combined_fn(x_t, t, drop_cond):
        return eps_uncond(x_t) + scale * (eps_cond(x_t) - eps_uncond(x_t))

    guided = s.ddim_sample(guided_fn, (B, T, A), cfg_scale=scale, generator=torch.Generator().manual_seed(0))
    manual = s.ddim_sample(combined_fn, (B, T, A), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(guided, manual)
    assert calls == [[False] * B + [True] * B] * 10  # one batched call per step: cond rows, then uncond rows


# ---------------------------------------------------------------- DiT


def test_timestep_embedding():
    emb = timestep_embedding(torch.tensor([0, 5, 99]), 8)
    assert emb.shape == (3, 8) and emb.dtype == torch.float32
    torch.testing.assert_close(emb[0], torch.tensor([1.0] * 4 + [0.0] * 4))
    assert timestep_embedding(torch.tensor([1.5]), 7).shape == (1, 7)


def test_config_validation():
    with pytest.raises(ValueError):
        dit_config("tiny", action_dim=A, horizon=T, cond_dim=C, heads=3)
    with pytest.raises(ValueError):
        dit_config("XL", action_dim=A, horizon=T, cond_dim=C)
    cfg = dit_config("S", action_dim=A, horizon=T, cond_dim=C, memory_dim=32, depth=2)
    assert (cfg.hidden, cfg.depth, cfg.heads, cfg.memory_dim) == (384, 2, 4, 32)


def test_dit_shapes_and_timestep_forms():
    model = tiny_dit(memory_dim=5).eval()
    randomize(model)
    x, c = torch.randn(B, T, A), torch.randn(B, C)
    t_long = torch.tensor([3, 3, 3])
    out = model(x, t_long, c)
    assert out.shape == (B, T, A)
    torch.testing.assert_close(model(x, t_long.float(), c), out)
    torch.testing.assert_close(model(x, torch.tensor(3), c), out)
    assert model(x[:, :5], t_long, c).shape == (B, 5, A)
    assert model(x, t_long, c, memory=torch.randn(B, 7, 5)).shape == (B, T, A)
    with pytest.raises(ValueError):
        tiny_dit()(x, t_long, c, memory=torch.randn(B, 7, 5))
    with pytest.raises(ValueError):
        model(torch.randn(B, T + 1, A), t_long, c)


def test_dit_zero_init_then_learns():
    model = tiny_dit()
    x, t, c = torch.randn(B, T, A), torch.randint(0, 100, (B,)), torch.randn(B, C)
    assert torch.equal(model(x, t, c), torch.zeros(B, T, A))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    F.mse_loss(model(x, t, c), torch.randn(B, T, A)).backward()
    opt.step()
    assert model(x, t, c).abs().min() > 0


def test_condition_dropout_is_seeded_and_per_row():
    model = tiny_dit(class_dropout=0.5)
    randomize(model)
    n = 64
    x, t, c = torch.randn(n, T, A), torch.randint(0, 100, (n,)), torch.randn(n, C)
    torch.manual_seed(0)
    first = model(x, t, c)
    torch.manual_seed(0)
    assert torch.equal(model(x, t, c), first)

    kept = model(x, t, c, drop_cond=torch.zeros(n, dtype=torch.bool))
    dropped = model(x, t, c, drop_cond=torch.ones(n, dtype=torch.bool))
    is_kept = (first == kept).flatten(1).all(1)
    is_dropped = (first == dropped).flatten(1).all(1)
    assert (is_kept ^ is_dropped).all()  # every row is exactly one of the two
    assert 10 < is_dropped.sum() < 54

    model.eval()
    assert torch.equal(model(x, t, c), kept)  # no dropout in eval


def test_drop_cond_forces_null_condition():
    model = tiny_dit().eval()
    randomize(model)
    x, t = torch.randn(B, T, A), torch.randint(0, 100, (B,))
    c1, c2 = torch.randn(B, C), torch.randn(B, C)
    drop = torch.ones(B, dtype=torch.bool)
    torch.testing.assert_close(model(x, t, c1, drop_cond=drop), model(x, t, c2, drop_cond=drop), rtol=0, atol=0)
    assert not torch.allclose(model(x, t, c1), model(x, t, c2))
    some = torch.tensor([True, False, True])
    mixed = model(x, t, c1, drop_cond=some)
    torch.testing.assert_close(mixed[some], model(x, t, c2, drop_cond=drop)[some])
    torch.testing.assert_close(mixed[~some], model(x, t, c1)[~some])


def test_memory_cross_attention_starts_off_and_learns():
    model = tiny_dit(memory_dim=5, class_dropout=0.0)
    x, t, c = torch.randn(B, T, A), torch.randint(0, 100, (B,)), torch.randn(B, C)
    mem1, mem2 = torch.randn(B, 7, 5), torch.randn(B, 7, 5)

    at_init = tiny_dit(memory_dim=5).eval()
    randomize(at_init, skip=("cross_attn.proj",))  # everything live except the zero-initialized output
    out = at_init(x, t, c, memory=mem1)
    assert out.abs().min() > 0
    torch.testing.assert_close(at_init(x, t, c, memory=mem2), out, rtol=0, atol=0)
    torch.testing.assert_close(at_init(x, t, c), out, rtol=0, atol=0)

    # the target is the mean memory token: learnable only through the cross-attention
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(30):
        memory = torch.randn(16, 7, 5)
        target = memory[..., :A].mean(1, keepdim=True).expand(16, T, A)
        loss = F.mse_loss(model(torch.randn(16, T, A), torch.randint(0, 100, (16,)), torch.randn(16, C), memory),
                          target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(block.cross_attn.proj.weight.abs().sum() > 0 for block in model.blocks)
    assert (model(x, t, c, memory=mem1) - model(x, t, c, memory=mem2)).abs().mean() > 1e-3


def test_memory_mask():
    model = tiny_dit(memory_dim=5).eval()
    randomize(model)
    x, t, c = torch.randn(B, T, A), torch.randint(0, 100, (B,)), torch.randn(B, C)
    memory = torch.randn(B, 7, 5)
    mask = torch.ones(B, 7, dtype=torch.bool)
    mask[0, 4:] = False  # sample 0: three padded tokens
    mask[1] = False  # sample 1: no memory at all
    out = model(x, t, c, memory=memory, memory_mask=mask)
    assert torch.isfinite(out).all()

    changed = memory.clone()
    changed[0, 4:] = torch.randn(3, 5)
    changed[1] = torch.randn(7, 5)
    torch.testing.assert_close(model(x, t, c, memory=changed, memory_mask=mask), out)
    torch.testing.assert_close(model(x[:1], t[:1], c[:1], memory=memory[:1, :4])[0], out[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(model(x, t, c)[1], out[1])


def dit_estimate(hidden: int, depth: int, cond_dim: int, action_dim: int, horizon: int) -> int:
    """Weights of the big matrices: per block 3h² (qkv) + h² (attn out) + 8h² (MLP) + 6h² (adaLN) = 18h²,
    plus the timestep MLP, condition and action projections, positions and the final adaLN."""
    h = hidden
    blocks = depth * 18 * h * h
    embed = TIMESTEP_FREQ_DIM * h + h * h + cond_dim * h + action_dim * h + horizon * h
    return blocks + embed + 2 * h * h + h * action_dim


@pytest.mark.parametrize("size", list(DIT_SIZES))
def test_preset_parameter_counts(size):
    cond_dim, action_dim, horizon = 4096, 7, 16
    with torch.device("meta"):  # shapes only: no memory, no initialization cost
        model = DiT(dit_config(size, action_dim=action_dim, horizon=horizon, cond_dim=cond_dim))
    hidden, depth, _ = DIT_SIZES[size]
    estimate = dit_estimate(hidden, depth, cond_dim, action_dim, horizon)
    assert 0.98 < model.num_params() / estimate < 1.02
    if size == "B":
        assert 100e6 < model.num_params() < 140e6
    assert model.num_params(trainable_only=True) == model.num_params()


def test_overfit_one_chunk_then_sample_it():
    schedule = NoiseSchedule(100)
    model = DiT(DiTConfig(action_dim=3, horizon=8, cond_dim=C, hidden=64, depth=2, heads=4, class_dropout=0.0))
    target = 0.8 * torch.sin(torch.linspace(0, 3, 8)[:, None] + torch.arange(3)[None])[None]  # [1, 8, 3]
    c = torch.randn(1, C)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    n = 64
    losses = []
    for _ in range(150):
        t = schedule.sample_timesteps(n)
        noise = torch.randn(n, 8, 3)
        loss = F.mse_loss(model(schedule.add_noise(target.expand(n, -1, -1), noise, t), t, c.expand(n, -1)), noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-20:]) / 20 < losses[0] / 5

    model.eval()
    actions = schedule.ddim_sample(lambda x_t, t, drop: model(x_t, t, c.expand(len(x_t), -1), drop_cond=drop),
                                   (8, 8, 3), steps=10, generator=torch.Generator().manual_seed(1))
    assert (actions - target).abs().mean() < 0.15
