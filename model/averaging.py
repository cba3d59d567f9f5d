"""Stochastic weight averaging of finished checkpoints (Izmailov et al. 2018, "Averaging Weights
Leads to Wider Optima and Better Generalization"), pure torch (no ``sim``, no ``service``).

The v2 EquiGQNet runs were continued twice with a restarted lr schedule (``train_v2.sh``:
``equigqnet_k64`` -> ``_k64b`` -> ``_k64c``), i.e. a cyclic schedule whose cycle ends are the
points SWA averages. The mean of the weights is not a network that has seen its own activations,
so the BatchNorm statistics are recomputed over training batches afterwards (the paper's step 2;
``torch.optim.swa_utils.update_bn`` does it, with a cumulative average).
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import torch
from torch.optim.swa_utils import AveragedModel, update_bn

from model.config import ModelConfig
from model.network import build_network
from model.train import BatchSource, _to_tensors, batch_logits, read_checkpoint

__all__ = ["average_checkpoints", "recompute_batchnorm"]


def average_checkpoints(paths: list[str | Path]) -> tuple[ModelConfig, torch.nn.Module, list[dict]]:
    """SWA's running mean w_SWA = (1/n) sum_i w_i over the checkpoints' parameters, equal weights.

    Every checkpoint must hold the same parameters (``ModelConfig.same_parameters``); the
    returned network's BatchNorm buffers are still the first checkpoint's: call
    :func:`recompute_batchnorm` before using it. Returns (config, network, sources)."""
    if len(paths) < 2:
        raise ValueError(f"paths: expected at least 2 checkpoints to average, got {len(paths)}")
    cfg, state, wid, _ = read_checkpoint(paths[0], "paths")
    net = build_network(cfg)
    net.load_state_dict(state)
    swa = AveragedModel(net)
    swa.update_parameters(net)  # the constructor copies but does not count: the first update does
    sources = [{"path": str(paths[0]), "weights_id": wid}]
    for p in paths[1:]:
        c, s, w, _ = read_checkpoint(p, "paths")
        if not c.same_parameters(cfg):
            raise ValueError(f"paths: {p} holds model {c.name!r} with other parameters than {cfg.name!r}")
        net.load_state_dict(s)
        swa.update_parameters(net)
        sources.append({"path": str(p), "weights_id": w})
    return cfg, swa.module, sources  # AveragedModel keeps its own copy of the network


class _Logits(torch.nn.Module):
    """``update_bn`` calls ``model(input)``: our networks take a grasp batch, not a tensor."""

    def __init__(self, net: torch.nn.Module, cfg: ModelConfig) -> None:
        super().__init__()
        self.net, self.cfg = net, cfg

    def forward(self, b: dict) -> torch.Tensor:
        return batch_logits(self.net, self.cfg, b)


@torch.no_grad()
def recompute_batchnorm(net: torch.nn.Module, cfg: ModelConfig, src: BatchSource, n_batches: int,
                        epoch: int = 0) -> int:
    """Reset every BatchNorm's running mean and variance and re-estimate them (cumulative average)
    from the first ``n_batches`` batches of ``src`` (training batches of ``epoch``: the
    distribution the statistics are meant to describe). Returns the batches used."""
    if n_batches < 1:
        raise ValueError(f"n_batches: expected >= 1, got {n_batches}")
    n = min(n_batches, src.n_batches())

    def batches() -> Iterator[dict]:
        for i in range(n):
            yield _to_tensors(src.batch(epoch, i), torch.device("cpu"))

    was_training = net.training
    update_bn(batches(), _Logits(net, cfg))
    net.train(was_training)
    return n
