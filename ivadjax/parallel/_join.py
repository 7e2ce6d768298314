"""Joining the processes of a run on several hosts, with errors that say what went wrong.

``jax.distributed.initialize`` ends the whole process (an abort with a C++ stack
trace) when its coordinator cannot be reached, or when a process never arrives,
after waiting out its timeout. :func:`join_processes` first has every process check
in with process 0 over a plain TCP connection on the coordinator's port: process 0
listens there until all ``num_processes - 1`` others have said who they are, checks
that they agree on the count and that no number is taken twice, answers all of them,
and closes the port; only then does every process call JAX, which finds all the
others alive. Everything that can go wrong before that is a ``ValueError`` of one
line: a malformed address, a port that process 0 cannot listen on, a coordinator
that never answers, processes that never check in, a count that differs, a number
that two processes give.
"""

from __future__ import annotations

import socket
import time

__all__ = ["join_processes", "rendezvous"]

_HELLO = "ivadjax-join"


def _address(coordinator) -> tuple[str, int]:
    """``"HOST:PORT"`` -> ``(host, port)``; ``[v6]:PORT`` for IPv6 addresses."""
    if not isinstance(coordinator, str) or ":" not in coordinator:
        raise ValueError(f"coordinator must be 'HOST:PORT', got {coordinator!r}")
    host, port = coordinator.rsplit(":", 1)
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"coordinator must be 'HOST:PORT' with a port in 1-65535, "
                         f"got {coordinator!r}")
    return host, int(port)


def _line(sock: socket.socket, deadline: float) -> str:
    """One newline-terminated message from ``sock`` before ``deadline`` ('' if none)."""
    buf = b""
    while not buf.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            return ""
        sock.settimeout(left)
        try:
            part = sock.recv(256)
        except (socket.timeout, OSError):
            return ""
        if not part or len(buf) > 4096:
            return ""
        buf += part
    return buf.decode("utf-8", "replace").strip()


def _serve(port: int, coordinator: str, num_processes: int, deadline: float) -> None:
    """Process 0: wait for every other process, check what each says, answer all."""
    try:
        if socket.has_dualstack_ipv6():  # IPv4 and IPv6, as JAX's coordinator listens
            server = socket.create_server(("", port), family=socket.AF_INET6,
                                          dualstack_ipv6=True)
        else:
            server = socket.create_server(("", port))
    except OSError as err:
        raise ValueError(f"coordinator {coordinator}: process 0 cannot listen on port "
                         f"{port} ({err.strerror or err}); choose a free port") from None
    peers: dict[int, socket.socket] = {}
    problem = None
    try:
        while len(peers) < num_processes - 1 and problem is None:
            left = deadline - time.monotonic()
            if left <= 0:
                missing = sorted(set(range(1, num_processes)) - set(peers))
                problem = (f"coordinator {coordinator}: process(es) "
                           f"{', '.join(map(str, missing))} of {num_processes} did not "
                           f"check in within the join timeout")
                break
            server.settimeout(left)
            try:
                conn, _ = server.accept()
            except (socket.timeout, OSError):
                continue
            words = _line(conn, min(deadline, time.monotonic() + 10)).split()
            if len(words) != 3 or words[0] != _HELLO or not all(w.isdigit() for w in words[1:]):
                conn.close()  # not one of ours (a port scanner, say): keep waiting
                continue
            n, pid = int(words[1]), int(words[2])
            if n != num_processes:
                problem = (f"coordinator {coordinator}: process {pid} counts {n} processes, "
                           f"process 0 counts {num_processes}")
            elif pid == 0 or pid in peers:
                problem = (f"coordinator {coordinator}: two processes have the process id "
                           f"{pid}")
            if problem is not None:
                conn.sendall(f"error {problem}\n".encode())
                conn.close()
            else:
                peers[pid] = conn
        reply = "ok\n" if problem is None else f"error {problem}\n"
        for conn in peers.values():
            try:
                conn.sendall(reply.encode())
            except OSError:
                pass
        for conn in peers.values():  # each peer closes first: its side keeps TIME_WAIT
            _line(conn, time.monotonic() + 5)
    finally:
        for conn in peers.values():
            conn.close()
        server.close()
    if problem is not None:
        raise ValueError(problem)


def _check_in(host: str, port: int, coordinator: str, num_processes: int, process_id: int,
              deadline: float) -> None:
    """Any other process: reach process 0 (retrying while it is not up yet), say who
    this process is, and wait for its answer."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise ValueError(f"coordinator {coordinator}: no process 0 answered there "
                             f"within the join timeout (is it started, and is "
                             f"{host} this run's first host?)")
        try:
            sock = socket.create_connection((host, port), timeout=min(left, 5.0))
            break
        except socket.gaierror as err:
            raise ValueError(f"coordinator {coordinator}: unknown host {host!r} "
                             f"({err.strerror or err})") from None
        except OSError:
            time.sleep(min(0.5, max(left, 0.0)))
    with sock:
        sock.sendall(f"{_HELLO} {num_processes} {process_id}\n".encode())
        answer = _line(sock, deadline)
    if answer == "ok":
        return
    if answer.startswith("error "):
        raise ValueError(answer[len("error "):])
    raise ValueError(f"coordinator {coordinator}: process 0 did not answer within the "
                     f"join timeout (another process may not have checked in)")


def rendezvous(coordinator: str, num_processes: int, process_id: int,
               timeout: float = 300.0) -> None:
    """Every process of a run checks in with process 0 before JAX joins them.

    Args:
        coordinator: ``"HOST:PORT"`` of process 0 (the port JAX's coordinator then uses).
        num_processes: how many processes take part; every one must give the same.
        process_id: this process's number, 0 to ``num_processes - 1``.
        timeout: seconds to wait for the others (process 0), or for process 0 (the
            others).

    Raises:
        ValueError: one line saying what is wrong (see the module's docstring).
    """
    host, port = _address(coordinator)
    if isinstance(num_processes, bool) or not isinstance(num_processes, int) or num_processes < 1:
        raise ValueError(f"num_processes must be an integer >= 1, got {num_processes!r}")
    if (isinstance(process_id, bool) or not isinstance(process_id, int)
            or not 0 <= process_id < num_processes):
        raise ValueError(f"process_id must be in [0, {num_processes - 1}], got {process_id!r}")
    if not isinstance(timeout, (int, float)) or not timeout > 0:
        raise ValueError(f"timeout must be > 0 seconds, got {timeout!r}")
    deadline = time.monotonic() + float(timeout)
    if num_processes == 1:
        return
    if process_id == 0:
        _serve(port, coordinator, num_processes, deadline)
    else:
        _check_in(host, port, coordinator, num_processes, process_id, deadline)


def join_processes(coordinator: str, num_processes: int, process_id: int,
                   timeout: float = 300.0) -> int:
    """:func:`rendezvous`, then ``jax.distributed.initialize`` on the same address.

    Call it before anything else uses JAX. On CPUs the collectives go through gloo.

    Returns:
        ``jax.process_index()``, this process's number.
    """
    rendezvous(coordinator, num_processes, process_id, timeout)
    import jax

    # CPU processes exchange their collectives through gloo (GPUs use NCCL regardless)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=num_processes,
                               process_id=process_id,
                               initialization_timeout=max(int(timeout), 1))
    return jax.process_index()
