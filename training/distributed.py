"""One DDP process per device: NCCL on GPUs, gloo on CPU (so CI can test the same path).

``launch(fn, devices, args)`` runs ``fn(rank, world_size, device, args)`` in every process.
Single-process runs call ``fn`` directly, without DDP. Multi-node runs pass the usual torch
variables (MASTER_ADDR, MASTER_PORT, WORLD_SIZE, NODE_RANK); by default everything is local.
"""
from __future__ import annotations

import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


class DeviceError(ValueError):
    """An impossible device request (e.g. a GPU id that is not there)."""


def parse_devices(gpus: str | None, procs: int) -> list[str]:
    """--gpus '0,1,2,3' -> ['cuda:0', ...]; no --gpus -> ``procs`` CPU processes."""
    if gpus is None or gpus.strip() == "":
        if procs < 1:
            raise DeviceError("--procs must be at least 1")
        return ["cpu"] * procs
    try:
        ids = [int(g) for g in gpus.split(",") if g.strip() != ""]
    except ValueError:
        raise DeviceError(f"--gpus takes a comma-separated list of GPU ids, got {gpus!r}") from None
    if not ids or len(set(ids)) != len(ids) or min(ids) < 0:
        raise DeviceError(f"--gpus {gpus!r}: give distinct non-negative ids")
    available = torch.cuda.device_count()
    if max(ids) >= available:
        raise DeviceError(f"--gpus {gpus!r} asks for GPU {max(ids)}, but this machine has "
                          f"{available} CUDA device(s); leave --gpus out to train on CPU")
    return [f"cuda:{i}" for i in ids]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _entry(local_rank: int, fn, devices: list[str], args, port: int) -> None:
    nodes = int(os.environ.get("NNODES", "1"))
    node_rank = int(os.environ.get("NODE_RANK", "0"))
    world = len(devices) * nodes
    rank = node_rank * len(devices) + local_rank
    device = devices[local_rank]
    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
    os.environ.setdefault("MASTER_PORT", str(port))
    backend = "nccl" if device.startswith("cuda") else "gloo"
    if device.startswith("cuda"):
        torch.cuda.set_device(device)
    # Each CPU process gets its share of the cores instead of all of them.
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // len(devices)))
    dist.init_process_group(backend, rank=rank, world_size=world)
    try:
        fn(rank, world, device, args)
    finally:
        dist.destroy_process_group()


def launch(fn, devices: list[str], args) -> None:
    nodes = int(os.environ.get("NNODES", "1"))
    if len(devices) == 1 and nodes == 1:
        fn(0, 1, devices[0], args)
        return
    port = int(os.environ.get("MASTER_PORT", 0)) or _free_port()
    mp.spawn(_entry, args=(fn, devices, args, port), nprocs=len(devices), join=True)


def is_main(rank: int) -> bool:
    return rank == 0


def all_reduce_mean(value: float, world: int, device: str) -> float:
    """Average a scalar over processes (for logging)."""
    if world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item()) / world
