"""Training one part of a model: freeze every parameter outside the named module paths.

A frozen part also keeps its BatchNorm running statistics (its modules stay in eval mode while
the rest trains), so a fine-tune of the head leaves the backbone exactly as it was, and
autograd does no backward pass through it.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn


class FreezeError(ValueError):
    """A ``train_only`` path that names no part of the model."""


def _inside(name: str, parts: Sequence[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in parts)


def freeze_except(model: nn.Module, parts: Sequence[str]) -> list[nn.Parameter]:
    """Turn off gradients outside ``parts`` (module paths such as ``head`` or
    ``head.attribute_heads``); returns the parameters left to train."""
    modules = dict(model.named_modules())
    missing = [p for p in parts if p not in modules]
    if missing:
        top = ", ".join(n for n, _ in model.named_children())
        raise FreezeError(f"train_only names {missing}, not modules of the model; its "
                          f"top-level modules: {top}")
    trained = []
    for name, param in model.named_parameters():
        param.requires_grad_(_inside(name, parts))
        if param.requires_grad:
            trained.append(param)
    if not trained:
        raise FreezeError(f"train_only {list(parts)} holds no parameters to train")
    return trained


def train_mode(model: nn.Module, parts: Sequence[str] | None) -> None:
    """``model.train()``, with every module wholly outside ``parts`` back in eval mode."""
    model.train()
    if parts is None:
        return
    for name, module in model.named_modules():
        holds_trained = _inside(name, parts) or any(p.startswith(name + ".") for p in parts)
        if name and not holds_trained:
            module.eval()
