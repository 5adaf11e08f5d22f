"""One action per control step from a policy server's chunks: :class:`DexClient`, by one of five execution schemes.

    client = DexClient("http://127.0.0.1:8000", scheme="temporal")
    client.reset()
    action = client.act(obs)          # obs: Observation or {"images", "state", "prompt"}

Schemes (``t`` counts ``act`` calls since ``reset``; chunks are first made absolute with the meaning the
server reports (:func:`~dexvla_client.actions.absolute`): ``relative`` chunks add the state at request time,
``delta`` chunks add its running sum, ``command`` chunks are executed as they are; gripper dims are always
absolute):

- ``sync``: request a chunk, execute its first ``replan`` actions (default: all), request again.
- ``temporal`` (ACT's temporal ensembling): request every step; the action for step ``t`` is the mean of
  every live chunk's prediction for ``t``, weighted ``exp(-decay * i)`` with ``i = 0`` the oldest.
- ``adaptive`` (CogACT's adaptive ensembling): request every step; predictions for ``t`` are weighted
  ``exp(alpha * cos(p_newest, p_i))``, so predictions that agree with the newest count most.
- ``async_blend`` (asynchronous execution, returned chunks blended on the client): after ``execute`` actions of a
  chunk the next request leaves on a background thread while the robot goes on; the new chunk takes over
  ``delay`` steps later. Its first ``delay`` actions are the ones executed meanwhile (frozen), and the following
  ones blend from the old chunk into the new with exponentially decaying weights over the overlap (the soft mask
  of real-time chunking, applied to the returned chunk). ``act`` never waits unless the answer is later than
  ``delay`` steps. This is not real-time chunking: that inpaints the next chunk inside the policy's sampler.
- ``rtc`` (real-time chunking; policies whose info says ``rtc``, the flow policies): asynchronous like
  ``async_blend``, but the request carries the executing chunk's remaining actions as the observation's ``prefix``
  and ``delay``; the server's sampler inpaints the new chunk from them (its first ``delay`` actions frozen to the
  old ones, the overlap guided towards them), and the client takes the new chunk as it comes, unblended.
"""

from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from .actions import absolute, to_delta
from .client import PolicyClient
from .types import Observation

SCHEMES = ("sync", "temporal", "adaptive", "async_blend", "rtc")
SCHEME_ALIASES: dict[str, str] = {}  # older names -> the scheme they stand for ("rtc" is real-time chunking now)


@dataclass
class _Plan:
    start: int  # the step its action 0 is for
    actions: np.ndarray  # absolute [T, D]


class DexClient:
    """A policy server driven one control step at a time (module docstring: the schemes and their parameters).

    Args:
        server: the server's ``http://HOST:PORT`` or a :class:`PolicyClient` of it.
        scheme: sync | temporal | adaptive | async_blend | rtc (real-time chunking, for policies that do it).
        replan: sync: actions executed per chunk (default: the whole chunk).
        decay: temporal: the weight of the i-th oldest live prediction is ``exp(-decay * i)``.
        alpha: adaptive: a prediction's weight is ``exp(alpha * cos(newest, it))``.
        execute: async_blend, rtc: actions of a chunk executed before the next request leaves (default:
            ``(T - delay) // 2``, at least 1).
        delay: async_blend, rtc: steps between a request leaving and its chunk taking over.
        token: the server's bearer token (with a URL).
        timeout: seconds one request may take (with a URL).
    """

    def __init__(self, server: str | PolicyClient, scheme: str = "sync", replan: int | None = None,
                 decay: float = 0.01, alpha: float = 0.1, execute: int | None = None, delay: int = 1,
                 token: str = "", timeout: float = 30.0):
        scheme = SCHEME_ALIASES.get(scheme, scheme)
        if scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
        self.client = server if isinstance(server, PolicyClient) else PolicyClient(server, token, timeout)
        self.info = self.client.info()
        T = self.info.horizon
        self.scheme = scheme
        self.replan = replan or T
        self.decay, self.alpha = decay, alpha
        self.delay = delay
        self.execute = execute if execute is not None else max(1, (T - delay) // 2)
        if not 0 < self.replan <= T:
            raise ValueError(f"replan must be in 1..{T} (the chunk length), got {self.replan}")
        if scheme in ("async_blend", "rtc") and not (delay >= 0 and self.execute >= 1 and self.execute + delay <= T):
            raise ValueError(f"{scheme} needs execute >= 1 and execute + delay <= {T} (the chunk length); "
                             f"got execute={self.execute}, delay={delay}")
        if scheme == "rtc" and not self.info.rtc:
            raise ValueError(f"the policy ({self.info.policy}) does not do real-time chunking (its /v1/info says rtc "
                             f"false; the flow policies do): use the async_blend scheme")
        self.timings: list[dict[str, float]] = []
        self.reset()

    def reset(self) -> None:
        """A new episode: the next request tells the server so (MemoryVLA clears its memory)."""
        self.t = 0
        self.first = True
        self.plans: deque[_Plan] = deque()
        self.pending: Future | None = None
        self.pending_start = 0

    def close(self) -> None:
        self.client.close()

    def _request(self, obs: Observation) -> np.ndarray:
        chunk, timings = self.client.act(obs, reset=self.first)
        self.first = False
        self.timings.append(timings)
        return absolute(chunk, obs.state)

    def act(self, observation: Observation | dict[str, Any], prompt: str | None = None) -> np.ndarray:
        """The action for this control step (absolute, in the dataset's action space)."""
        obs = _observation(observation, prompt, self.t)
        action = getattr(self, f"_{self.scheme}")(obs)
        self.t += 1
        return action

    # ---- schemes
    def _sync(self, obs: Observation) -> np.ndarray:
        if not self.plans or self.t - self.plans[0].start >= self.replan:
            self.plans = deque([_Plan(self.t, self._request(obs))])
        p = self.plans[0]
        return p.actions[self.t - p.start]

    def _live(self, obs: Observation) -> list[np.ndarray]:
        """Request a chunk for this step, drop expired ones, and return every live prediction for step t
        (oldest first)."""
        self.plans.append(_Plan(self.t, self._request(obs)))
        while self.t - self.plans[0].start >= len(self.plans[0].actions):
            self.plans.popleft()
        return [p.actions[self.t - p.start] for p in self.plans]

    def _temporal(self, obs: Observation) -> np.ndarray:
        preds = np.stack(self._live(obs))
        w = np.exp(-self.decay * np.arange(len(preds)))
        return ((w[:, None] * preds).sum(0) / w.sum()).astype(np.float32)

    def _adaptive(self, obs: Observation) -> np.ndarray:
        preds = np.stack(self._live(obs)).astype(np.float64)
        ref = preds[-1]
        cos = preds @ ref / (np.linalg.norm(preds, axis=1) * np.linalg.norm(ref) + 1e-12)
        w = np.exp(self.alpha * cos)
        return ((w[:, None] * preds).sum(0) / w.sum()).astype(np.float32)

    def _async_blend(self, obs: Observation) -> np.ndarray:
        return self._asynchronous(obs, inpainted=False)

    def _rtc(self, obs: Observation) -> np.ndarray:
        return self._asynchronous(obs, inpainted=True)

    def _asynchronous(self, obs: Observation, inpainted: bool) -> np.ndarray:
        """async_blend (the returned chunk blended here) or rtc (the request carries the prefix the server's
        sampler inpaints from; the chunk is taken as it comes)."""
        if not self.plans:
            self.plans.append(_Plan(self.t, self._request(obs)))
        if self.pending is not None and self.t - self.pending_start == self.delay:
            new = self.pending.result()  # waits only if the server is slower than `delay` steps
            self.pending = None
            old = self.plans[0]
            self.plans[0] = _Plan(self.pending_start, new if inpainted else self._blend(old, new, self.pending_start))
        p = self.plans[0]
        i = self.t - p.start
        if self.pending is None and i >= self.execute:
            ask = self._with_prefix(obs, p.actions[i:]) if inpainted else obs
            self.pending, self.pending_start = self._in_background(ask), self.t
            if self.delay == 0:
                return self._take_now()
        return p.actions[i]

    def _with_prefix(self, obs: Observation, ahead: np.ndarray) -> Observation:
        """``obs`` carrying the executing chunk's actions from this step on (absolute here) in the served meaning."""
        meaning = self.info.meaning
        served = ahead if meaning in ("absolute", "command") else to_delta(
            ahead, np.asarray(obs.state, np.float32).reshape(-1), meaning, self.info.gripper_dims)
        return Observation(obs.images, obs.state, obs.prompt, obs.step, prefix=np.asarray(served, np.float32),
                           delay=min(self.delay, len(ahead)))

    def _take_now(self) -> np.ndarray:
        new = self.pending.result()
        self.pending = None
        self.plans[0] = _Plan(self.t, new)
        return new[0]

    def _blend(self, old: _Plan, new: np.ndarray, start: int) -> np.ndarray:
        """The new chunk with the delay prefix frozen to the old chunk's actions and the rest of the overlap blended
        from old to new with real-time chunking's soft mask ``w = c (e^c - 1) / (e - 1)``, ``c`` falling from 1 to 0."""
        out = new.copy()
        lo = start - old.start  # the old chunk's index for the new chunk's action 0
        overlap = min(len(new), len(old.actions) - lo)
        d = self.delay
        out[:d] = old.actions[lo:lo + d]
        n = overlap - d
        if n > 0:
            c = (n - np.arange(n)) / (n + 1)
            w = (c * np.expm1(c) / np.expm1(1.0))[:, None]
            out[d:overlap] = w * old.actions[lo + d:lo + overlap] + (1 - w) * new[d:overlap]
        return out

    def _in_background(self, obs: Observation) -> Future:
        fut: Future = Future()

        def run() -> None:
            try:
                fut.set_result(self._request(obs))
            except BaseException as e:  # noqa: BLE001 - the thread hands every outcome to the Future's waiter
                fut.set_exception(e)

        threading.Thread(target=run, daemon=True, name="dexclient-async-blend").start()
        return fut


def _observation(obs: Observation | dict[str, Any], prompt: str | None, step: int) -> Observation:
    """An Observation of ``obs`` with the prompt (``prompt`` wins) and the step (its own, else ``step``)."""
    if isinstance(obs, Observation):
        return Observation(obs.images, obs.state, prompt if prompt is not None else obs.prompt,
                           obs.step if obs.step is not None else step)
    if not isinstance(obs, dict) or "images" not in obs or "state" not in obs:
        raise ValueError("observation: an Observation or a dict with 'images' and 'state' expected")
    text = prompt if prompt is not None else obs.get("prompt")
    if text is None:
        raise ValueError("observation has no prompt: pass prompt=")
    return Observation(dict(obs["images"]), np.asarray(obs["state"], np.float32), text, step)
