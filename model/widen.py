"""Function-preserving growth of EquiGQNet (Net2Net-style: Chen, Goodfellow & Shlens 2016,
"Net2Net: Accelerating Learning via Knowledge Transfer"): wider retained equivariant channels, and
a residual point-wise layer after MixConv (``ModelConfig.point_hidden``), and MixConv's grasp-frame
point block (``ModelConfig.point_local``, which starts at zero like the layer's output).

The paper keeps one vector channel per encoder level (``ModelConfig.equiv_widths`` (1, 1, 1, 1)),
so MixConv sees 3 numbers per point and level. A checkpoint trained that way starts a run with more
retained channels without losing what it learned: each level's GVN gets fresh rows for the new
output channels, and every weight that reads them (the other channels' gates, MixConv) starts at
zero, so the widened network scores exactly as the checkpoint did until training moves it. An
added point-wise layer is residual with its output layer at zero, which leaves the function as it
was in the same way.
"""
from __future__ import annotations

import torch

from model.config import ModelConfig
from model.network import build_network

__all__ = ["can_widen", "widen_state"]


def can_widen(old: ModelConfig, new: ModelConfig) -> bool:
    """True when ``new`` differs from ``old`` only by wider (>=) ``equiv_widths`` and/or a point-wise
    layer ``old`` lacks (``point_hidden`` 0 -> > 0), ``point_local`` added, and fields that carry no weights
    (``ModelConfig.WEIGHT_NEUTRAL``), on the GVN encoder."""
    a, b = old.to_dict(), new.to_dict()
    others = all(a[k] == b[k] for k in a if k not in old.WEIGHT_NEUTRAL + ("equiv_widths", "point_hidden", "point_local"))
    widths = len(old.equiv_widths) == len(new.equiv_widths) and all(
        n >= o for o, n in zip(old.equiv_widths, new.equiv_widths))
    layer = old.point_hidden == new.point_hidden or old.point_hidden == 0
    local = old.point_local == new.point_local or not old.point_local
    return others and widths and layer and local and old.kind == "gq" and old.encoder == "gvn"


def _channel_map(c_equiv: int, c_equiv_new: int, c_prop: int) -> torch.Tensor:
    """New index of each old GVN output channel: the retained ones first (unchanged), then the
    propagated ones, shifted past the new retained channels."""
    old = torch.arange(c_equiv + c_prop)
    return torch.where(old < c_equiv, old, old + (c_equiv_new - c_equiv))


def widen_state(state: dict[str, torch.Tensor], old: ModelConfig, new: ModelConfig,
                seed: int = 0) -> dict[str, torch.Tensor]:
    """``old``'s state dict -> a state dict for ``new`` (wider ``equiv_widths``, and/or an added
    point-wise layer) computing the same function. New GVN rows (``W_KQ``, ``W_g``) take a fresh, ``seed``-ed initialisation; the old
    channels' gates read the new channels' invariants through zero weights, and MixConv reads the
    new aligned vectors through zero columns. Raises ValueError naming ``new`` when the configs
    differ otherwise."""
    if not can_widen(old, new):
        raise ValueError(f"new: equiv_widths {new.equiv_widths} must widen {old.equiv_widths} level by level "
                         f"and point_hidden {new.point_hidden} may only be added to {old.point_hidden} (point_local "
                         f"{new.point_local} likewise to {old.point_local}), every other "
                         "weight-bearing field equal, on a GVN EquiGQNet")
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        out = {k: v.clone() for k, v in build_network(new).state_dict().items()}
    added = {k for k in out if k.startswith("maf.point_mlp.")} if old.point_hidden != new.point_hidden else set()
    if new.point_local and not old.point_local:  # MixConv's grasp-frame block: build_network's zeros
        added.add("maf.mix.W_p")
    if set(out) - added != set(state):
        raise ValueError(f"new: the widened network's parameters do not match the checkpoint's "
                         f"({sorted((set(out) - added) ^ set(state))[:4]})")
    # an added point-wise layer keeps build_network's init: its output layer is zero (residual)
    props = tuple(old.prop_widths) + (0,)
    done = set()
    for lvl, (ce, ce_new, cp) in enumerate(zip(old.equiv_widths, new.equiv_widths, props)):
        pre = f"encoder.levels.{lvl}.block."
        m = _channel_map(ce, ce_new, cp)
        c_old, c_new = ce + cp, ce_new + cp
        W_KQ = out[pre + "W_KQ"]  # rows [W_K; W_Q]
        W_KQ[m] = state[pre + "W_KQ"][:c_old]
        W_KQ[c_new + m] = state[pre + "W_KQ"][c_old:]
        for name in ("bn.weight", "bn.bias", "bn.running_mean", "bn.running_var", "W_g.bias"):
            out[pre + name][m] = state[pre + name]
        out[pre + "bn.num_batches_tracked"] = state[pre + "bn.num_batches_tracked"].clone()
        W_g = out[pre + "W_g.weight"]
        W_g[m] = 0.0  # the old gates ignore the new channels' invariants ...
        W_g[m.unsqueeze(1), m.unsqueeze(0)] = state[pre + "W_g.weight"]  # ... and read the old ones as before
        # MixConv's input of this level: channel-major (C, 3) flattened; the old channels come first
        W_x = out[f"maf.mix.W_x.{lvl}"]
        W_x.zero_()
        W_x[:, : 3 * ce] = state[f"maf.mix.W_x.{lvl}"]
        done |= {pre + n for n in ("W_KQ", "bn.weight", "bn.bias", "bn.running_mean", "bn.running_var",
                                   "bn.num_batches_tracked", "W_g.weight", "W_g.bias")} | {f"maf.mix.W_x.{lvl}"}
    for k in set(state) - done:  # everything else, the added layer aside, as the checkpoint holds it
        if out[k].shape != state[k].shape:
            raise ValueError(f"new: {k} has shape {tuple(out[k].shape)}, the checkpoint {tuple(state[k].shape)}")
        out[k] = state[k].clone()
    return out
