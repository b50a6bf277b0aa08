"""One DDP process per device: NCCL on GPUs, gloo on CPU (so CI can test the same path).

``launch(fn, devices, args)`` runs ``fn(rank, world_size, device, args)`` in every process.
Single-process runs call ``fn`` directly, without DDP. Multi-node runs set MASTER_ADDR, MASTER_PORT, NNODES (nodes, each with the same
devices) and NODE_RANK; the world size is devices × NNODES. By default everything is local.
"""
from __future__ import annotations

import os
import signal
import socket
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


class DeviceError(ValueError):
    """An impossible device request (e.g. a GPU id that is not there)."""


def _cpuinfo_field(name: str, cpuinfo: str | None) -> str | None:
    """The first ``name : value`` of /proc/cpuinfo (or of the text given); None off Linux."""
    if cpuinfo is None:
        try:
            cpuinfo = open("/proc/cpuinfo", encoding="utf-8", errors="replace").read()
        except OSError:
            return None
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == name:
            return value.strip()
    return None


def cpu_model(cpuinfo: str | None = None) -> str:
    return _cpuinfo_field("model name", cpuinfo) or "unknown"


def native_cpu_bf16(cpuinfo: str | None = None) -> bool | None:
    """Whether the CPU computes bfloat16 natively (AVX512-BF16 or AMX-BF16); None if unknown.

    Without either, torch's CPU bf16 matmuls are emulated: measured 50x slower than float32 on
    an AVX2-only AMD EPYC (benchmarks/bench_bf16.py), so `--bf16` would slow training down.
    """
    flags = _cpuinfo_field("flags", cpuinfo)
    if flags is None:
        return None
    return bool({"avx512_bf16", "amx_bf16"} & set(flags.split()))


def bf16_warning(devices: list[str], bf16: bool, cpuinfo: str | None = None) -> str | None:
    """The line train.py prints when --bf16 would run emulated on this CPU, else None."""
    if not bf16 or not devices[0].startswith("cpu") or native_cpu_bf16(cpuinfo) is not False:
        return None
    return (f"warning: --bf16 on a CPU without native bfloat16 ({cpu_model(cpuinfo)}: no "
            "avx512_bf16 or amx_bf16 flag): its bf16 matmuls are emulated, tens of times "
            "slower than float32 (benchmarks/bench_bf16.py); leave --bf16 out here")


def parse_devices(gpus: str | None, procs: int) -> list[str]:
    """--gpus '0,1,2,3' -> ['cuda:0', ...]; no --gpus -> ``procs`` CPU processes."""
    if gpus is not None and gpus.strip() == "":    # (it trained on the CPU without a word)
        raise DeviceError("--gpus is empty: give GPU ids (--gpus 0,1), or leave it out to "
                          "train on the CPU")
    if gpus is None:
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


class WorkerError(ValueError):
    """A DDP process stopped on one of the errors ``launch`` was told to expect; its message is
    that error's (the one-line errors a single-process run gives)."""


def _entry(local_rank: int, fn, devices: list[str], args, port: int, expected=(),
           reports=None) -> None:
    from matching.cli import one_line_warnings
    from common.interrupt import FORWARDED_STOP, StoppedAtStep, _raise_interrupt
    one_line_warnings()          # as the single process's: one line each, not two
    if FORWARDED_STOP is not None:   # a stop before training starts: at once, nothing to save
        signal.signal(FORWARDED_STOP, _raise_interrupt)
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
    try:
        dist.init_process_group(backend, rank=rank, world_size=world)
    except RuntimeError as exc:      # torch's DistNetworkError: 40 lines of traceback
        reports.put(("error", f"process {rank} could not join the process group at "
                              f"{os.environ['MASTER_ADDR']}:{os.environ['MASTER_PORT']} "
                              f"({str(exc).splitlines()[0]}); is another run using that "
                              f"MASTER_PORT?"))
        raise SystemExit(2) from None
    try:
        fn(rank, world, device, args)
        if rank == 0:                # (a stop asked for in the last step lets the run finish)
            reports.put(("finished",))
    except StoppedAtStep as exc:     # every process stops at the same step; the first saved it
        if rank == 0:
            reports.put(("stopped", exc.step, str(exc.path)))
    except expected as exc:
        # Hand the message to the parent (which prints one line) instead of a traceback;
        # the non-zero exit makes spawn stop the other processes.
        reports.put(("error", f"{exc} (process {rank})"))
        raise SystemExit(2) from None
    finally:
        dist.destroy_process_group()


def launch(fn, devices: list[str], args, expected: tuple[type[BaseException], ...] = ()) -> None:
    """Run ``fn`` on every device. An error of the ``expected`` types in any process is raised
    here as a WorkerError with that error's message (the first process's to fail, where several
    did); a single process raises it itself.

    A Ctrl-C or SIGTERM that reaches this process (a terminal's reaches the others too;
    ``kill PID`` only this one) is passed on as a stop request: every process stops after the
    same step, the first saves it, and StoppedAtStep is raised here, as a single process
    raises it. A second one stops them at once."""
    nodes = int(os.environ.get("NNODES", "1"))
    if len(devices) == 1 and nodes == 1:
        fn(0, 1, devices[0], args)
        return
    port = int(os.environ.get("MASTER_PORT", 0)) or _free_port()
    reports = mp.get_context("spawn").SimpleQueue()
    context = mp.start_processes(_entry, args=(fn, devices, args, port, tuple(expected),
                                               reports),
                                 nprocs=len(devices), join=False, start_method="spawn")
    try:
        with _passing_on_stops(context.processes) as stops:
            while not context.join(timeout=0.5):
                pass
    except mp.ProcessExitedException as exc:
        messages = [m for m in _drain(reports) if m[0] == "error"]
        if messages:
            raise WorkerError(messages[0][1]) from None
        if exc.signal_name:          # killed outright (the OOM killer, kill -9)
            raise WorkerError(f"process {exc.error_index} was killed by {exc.signal_name} "
                              f"(out of memory?); the others were stopped") from None
        raise
    from common.interrupt import StoppedAtStep
    reported = _drain(reports)
    for report in reported:
        if report[0] == "stopped":
            raise StoppedAtStep(report[1], Path(report[2]))
    if stops and ("finished",) not in reported:   # stopped before a step could be saved
        raise KeyboardInterrupt


def _drain(queue) -> list[tuple]:
    items = []
    while not queue.empty():
        items.append(queue.get())
    return items


@contextmanager
def _passing_on_stops(processes):
    """While inside, this process's first SIGINT or SIGTERM is sent on to ``processes`` as
    common.interrupt.FORWARDED_STOP; the second kills them and raises KeyboardInterrupt.
    Yields the list of the signals received."""
    from common.interrupt import FORWARDED_STOP, signals_to
    seen = []           # the signals received, yielded
    if FORWARDED_STOP is None:
        yield seen
        return

    def on_signal(signum, frame):
        seen.append(signum)
        for process in processes:
            if process.is_alive():
                if len(seen) == 1:
                    os.kill(process.pid, FORWARDED_STOP)
                else:
                    process.kill()
        if len(seen) > 1:
            raise KeyboardInterrupt
    with signals_to(on_signal):
        yield seen


def is_main(rank: int) -> bool:
    return rank == 0


def all_reduce_mean(value: float, world: int, device: str) -> float:
    """Average a scalar over processes: the logged loss, and the step's finite-gradient vote
    (every process must take or skip the same optimiser step)."""
    if world == 1:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=device)
    dist.all_reduce(t)
    return float(t.item()) / world
