"""Communication graph: whom each car hears, as lists and as an adjacency matrix.

Pure functions on plain inputs, shared by the in-process simulator (no Zenoh)
and the firmware's :class:`comms.link.BeaconLink` (which subscribes to
exactly the beacons these functions name).

Edges: directed ``(from, to)`` means ``to`` hears ``from``; undirected means
both hear each other.
"""
from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np


def _check(robot_ids: Sequence[str], edges: Iterable[Sequence[str]]) -> list[tuple[str, str]]:
    ids = list(robot_ids)
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate robot ids in {ids}")
    known = set(ids)
    out: list[tuple[str, str]] = []
    for i, e in enumerate(edges):
        if len(e) != 2:
            raise ValueError(f"edge {i} {list(e)!r}: expected a pair [from, to]")
        a, b = e[0], e[1]
        for r in (a, b):
            if r not in known:
                raise ValueError(f"edge {i} [{a}, {b}]: unknown robot id {r!r} (known: {ids})")
        if a == b:
            raise ValueError(f"edge {i} [{a}, {b}]: self-loop")
        out.append((a, b))
    return out


def hears(robot_ids: Sequence[str], edges: Iterable[Sequence[str]], directed: bool) -> dict[str, list[str]]:
    """Whom each car hears.

    Parameters
    ----------
    robot_ids : sequence of str
        All cars, in scenario order.
    edges : iterable of (str, str)
        Graph edges; directed ``(from, to)`` means ``to`` hears ``from``.
    directed : bool
        Whether edges are one-way.

    Returns
    -------
    dict of str to list of str
        For every car (in scenario order), the cars it hears, sorted in
        scenario order, without duplicates.

    Raises
    ------
    ValueError
        An edge names an unknown id, or is a self-loop (the message names the edge).
    """
    checked = _check(robot_ids, edges)
    heard: dict[str, set[str]] = {r: set() for r in robot_ids}
    for a, b in checked:
        heard[b].add(a)
        if not directed:
            heard[a].add(b)
    order = {r: i for i, r in enumerate(robot_ids)}
    return {r: sorted(heard[r], key=order.__getitem__) for r in robot_ids}


def adjacency_matrix(robot_ids: Sequence[str], edges: Iterable[Sequence[str]], directed: bool) -> np.ndarray:
    """Adjacency matrix, ``a[i, j] = 1`` when car i hears car j.

    Parameters
    ----------
    robot_ids, edges, directed
        As for :func:`hears`.

    Returns
    -------
    numpy.ndarray
        ``(N, N)`` float64 of 0/1, zero diagonal, rows and columns in
        ``robot_ids`` order. Symmetric when undirected.

    Raises
    ------
    ValueError
        As for :func:`hears`.
    """
    h = hears(robot_ids, edges, directed)
    idx = {r: i for i, r in enumerate(robot_ids)}
    a = np.zeros((len(idx), len(idx)), dtype=np.float64)
    for r, js in h.items():
        for j in js:
            a[idx[r], idx[j]] = 1.0
    return a


def hears_reference(robot_id: str, reference_to: Iterable[str]) -> bool:
    """Whether a car hears the remote-control reference.

    Parameters
    ----------
    robot_id : str
        The car.
    reference_to : iterable of str
        The scenario's ``topology.reference_to``.

    Returns
    -------
    bool
    """
    return robot_id in set(reference_to)


def check_reference_to(robot_ids: Sequence[str], reference_to: Iterable[str]) -> list[str]:
    """Validate ``reference_to`` against the robot ids.

    Returns
    -------
    list of str
        ``reference_to`` as a list.

    Raises
    ------
    ValueError
        When it names an unknown robot id.
    """
    known = set(robot_ids)
    out = list(reference_to)
    for i, r in enumerate(out):
        if r not in known:
            raise ValueError(f"reference_to[{i}]: unknown robot id {r!r} (known: {list(robot_ids)})")
    return out
