"""The openpi protocol's observation keys and what each carries, defined once for the server (``dexvla serve
--protocol openpi``), a checkpoint's ``inference.openpi_map`` and the evaluator of openpi servers (``dostwins eval
--policy openpi://``).

A mapping is openpi key -> target: a camera name, ``"state"`` (several keys: concatenated in order) or
``"prompt"``. The defaults: ``observation/image`` -> the first camera, ``observation/wrist_image`` -> the second,
``observation/<name>`` -> any further one, ``observation/state`` -> the state, ``prompt`` -> the prompt. A declared
entry replaces the entries of the mapping below it that name the same key or the same target.
"""

from __future__ import annotations

IMAGE_KEYS = ("observation/image", "observation/wrist_image")
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
TARGETS = ("state", "prompt")  # the targets that are not cameras


def check_map(mapping: dict[str, str], where: str = "openpi map") -> None:
    """ValueError unless ``mapping`` holds non-empty string keys and targets."""
    for key, target in mapping.items():
        if not isinstance(key, str) or not key or not isinstance(target, str) or not target:
            raise ValueError(f"{where}: openpi key -> camera, 'state' or 'prompt' (non-empty strings) expected, got "
                             f"{key!r}: {target!r}")


def default_keys(cameras: list[str], state_dim: int) -> dict[str, str]:
    """The default openpi keys of a policy's cameras (in camera order), its state (if it takes one) and prompt."""
    out = {(IMAGE_KEYS[i] if i < len(IMAGE_KEYS) else f"observation/{cam}"): cam for i, cam in enumerate(cameras)}
    if state_dim:
        out[STATE_KEY] = "state"
    out[PROMPT_KEY] = "prompt"
    return out


def resolve_keys(declared: dict[str, str], cameras: list[str], state_dim: int, base: dict[str, str] | None = None,
                 complete: bool = True) -> dict[str, str]:
    """``declared`` over ``base`` (default: :func:`default_keys`): openpi key -> camera | "state" | "prompt".
    Refused (ValueError naming the entry): a target that is none of ``cameras`` nor state / prompt, a camera or the
    prompt under two keys, state for a policy without one; with ``complete``, a camera or a state without a key."""
    check_map(declared)
    base = default_keys(cameras, state_dim) if base is None else base
    out = {k: v for k, v in base.items() if k not in declared and v not in declared.values()}
    out.update(declared)
    seen: dict[str, str] = {}
    for key, target in out.items():
        if target not in cameras and target not in TARGETS:
            raise ValueError(f"openpi key {key!r} -> {target!r}: not a camera of the policy "
                             f"({', '.join(cameras) or 'none'}), 'state' or 'prompt'")
        if target == "state" and not state_dim:
            raise ValueError(f"openpi key {key!r} -> state: the policy takes no state")
        if target != "state" and target in seen:
            raise ValueError(f"openpi keys {seen[target]!r} and {key!r} both carry {target!r}")
        seen[target] = key
    missing = [c for c in cameras if c not in seen]
    if complete and missing:
        raise ValueError(f"camera(s) {', '.join(missing)} have no openpi key; map one, e.g. "
                         f"--openpi-map observation/{missing[0]}={missing[0]}")
    if complete and state_dim and "state" not in seen:
        raise ValueError("the policy's state has no openpi key; map one, e.g. --openpi-map observation/state=state")
    return out
