"""base.topology: who hears whom, adjacency, reference, validation."""
from __future__ import annotations

import numpy as np
import pytest

from base.topology import adjacency_matrix, check_reference_to, hears, hears_reference

IDS = ["A", "B", "C"]


def test_directed_paper_figure_2() -> None:
    # A hears C, B hears A, C hears B: edges [from, to].
    edges = [("C", "A"), ("A", "B"), ("B", "C")]
    assert hears(IDS, edges, directed=True) == {"A": ["C"], "B": ["A"], "C": ["B"]}
    a = adjacency_matrix(IDS, edges, directed=True)
    np.testing.assert_array_equal(a, [[0, 0, 1], [1, 0, 0], [0, 1, 0]])


def test_undirected_paper_figure_1() -> None:
    edges = [("A", "B"), ("B", "C"), ("A", "C")]
    assert hears(IDS, edges, directed=False) == {"A": ["B", "C"], "B": ["A", "C"], "C": ["A", "B"]}
    a = adjacency_matrix(IDS, edges, directed=False)
    np.testing.assert_array_equal(a, a.T)
    np.testing.assert_array_equal(a, np.ones((3, 3)) - np.eye(3))


def test_order_and_duplicates() -> None:
    edges = [("C", "B"), ("A", "B"), ("C", "B")]
    assert hears(IDS, edges, directed=True) == {"A": [], "B": ["A", "C"], "C": []}


def test_isolated_and_empty() -> None:
    assert hears(IDS, [], directed=False) == {"A": [], "B": [], "C": []}
    assert adjacency_matrix(IDS, [], True).shape == (3, 3)


@pytest.mark.parametrize("edge,word", [(("A", "Z"), "unknown"), (("A", "A"), "self-loop")])
def test_bad_edges_name_the_edge(edge: tuple[str, str], word: str) -> None:
    with pytest.raises(ValueError) as ei:
        hears(IDS, [("A", "B"), edge], directed=True)
    assert word in str(ei.value) and f"[{edge[0]}, {edge[1]}]" in str(ei.value) and "edge 1" in str(ei.value)


def test_reference() -> None:
    assert hears_reference("A", ["A"]) and not hears_reference("B", ["A"])
    assert check_reference_to(IDS, ("A", "C")) == ["A", "C"]
    with pytest.raises(ValueError, match="Q"):
        check_reference_to(IDS, ["Q"])


def test_matches_scenario_topology_if_present() -> None:
    scenario = pytest.importorskip("base.config")
    t = scenario.Topology(True, (("C", "A"), ("A", "B"), ("B", "C")), ("A",))
    assert t.hears(IDS) == hears(IDS, t.edges, t.directed)
