"""GraphSAGE encoder: pure-torch SAGEConv against DGL's, and backend switching."""

import dgl.nn as dgl_nn   # a requirement: a broken install fails this file rather than skipping
import pytest
import torch

from models.sage import (GraphSAGEEncoder, TorchSAGEConv, directed_edges, sage_conv_torch,
                         to_dgl_graph)


def random_edges(num_nodes: int, num_edges: int, isolated: int, seed: int) -> torch.Tensor:
    """Undirected (E, 2) edges with i < j, each once, avoiding the last ``isolated`` vertices."""
    gen = torch.Generator().manual_seed(seed)
    reach = num_nodes - isolated
    pairs = torch.randint(0, reach, (num_edges, 2), generator=gen)
    pairs = torch.sort(pairs, dim=1).values
    pairs = pairs[pairs[:, 0] < pairs[:, 1]]
    return torch.unique(pairs, dim=0)


def count_dgl_layer_calls(monkeypatch) -> list:
    """Counts the calls of DGL's SAGEConv.forward from now on (one entry per call), so a test
    that says "with DGL" can show DGL computed its result."""
    calls = []
    forward = dgl_nn.SAGEConv.forward
    monkeypatch.setattr(dgl_nn.SAGEConv, "forward",
                        lambda self, *a, **k: calls.append(1) or forward(self, *a, **k))
    return calls


def test_torch_layer_matches_hand_computed_mean_and_gcn():
    """Path graph 0-1-2 plus isolated vertex 3, checked against the formulas directly."""
    layer = TorchSAGEConv(2, 2, "mean")
    with torch.no_grad():
        layer.fc_self.weight.copy_(torch.eye(2))
        layer.fc_self.bias.fill_(0.5)
        layer.fc_neigh.weight.copy_(2 * torch.eye(2))
    feat = torch.tensor([[1.0, 0.0], [0.0, 1.0], [3.0, 3.0], [7.0, -7.0]])
    graph = directed_edges(torch.tensor([[0, 1], [1, 2]]), 4)
    neigh_mean = torch.tensor([[0.0, 1.0], [2.0, 1.5], [0.0, 1.0], [0.0, 0.0]])
    expected = feat + 0.5 + 2 * neigh_mean
    assert torch.allclose(layer(graph, feat), expected)

    gcn = TorchSAGEConv(2, 2, "gcn")
    with torch.no_grad():
        gcn.fc_neigh.weight.copy_(torch.eye(2))
        gcn.bias.fill_(1.0)
    with_self = torch.tensor([[0.5, 0.5], [4 / 3, 4 / 3], [1.5, 2.0], [7.0, -7.0]])
    assert torch.allclose(gcn(graph, feat), with_self + 1.0)


@pytest.mark.parametrize("aggregator", ["mean", "gcn"])
@pytest.mark.parametrize("dims", [(256, 128), (128, 128), (128, 256)])
def test_torch_layer_equals_dgl_layer(aggregator, dims):
    torch.manual_seed(0)
    num_nodes = 60
    edges = random_edges(num_nodes, 150, isolated=7, seed=1)
    feat = torch.randn(num_nodes, dims[0])
    reference = dgl_nn.SAGEConv(dims[0], dims[1], aggregator)
    ours = TorchSAGEConv(dims[0], dims[1], aggregator)
    assert list(ours.state_dict()) == list(reference.state_dict())
    ours.load_state_dict(reference.state_dict())
    expected = reference(to_dgl_graph(edges, num_nodes), feat)
    got = ours(directed_edges(edges, num_nodes), feat)
    assert torch.allclose(got, expected, atol=1e-5)
    # and the other way round: our random init loaded into DGL
    ours.reset_parameters()
    reference.load_state_dict(ours.state_dict())
    assert torch.allclose(ours(directed_edges(edges, num_nodes), feat),
                          reference(to_dgl_graph(edges, num_nodes), feat), atol=1e-5)


@pytest.mark.parametrize("aggregator", ["mean", "gcn"])
def test_graph_without_edges_matches_dgl(aggregator):
    reference = dgl_nn.SAGEConv(256, 128, aggregator)
    feat = torch.randn(5, 256)
    edges = torch.zeros(0, 2, dtype=torch.long)
    expected = reference(to_dgl_graph(edges, 5), feat)
    assert torch.allclose(sage_conv_torch(reference, feat, directed_edges(edges, 5), aggregator),
                          expected, atol=1e-5)


def test_encoder_backends_agree_and_share_state_dict_keys(monkeypatch):
    dgl_calls = count_dgl_layer_calls(monkeypatch)
    torch.manual_seed(0)
    dgl_encoder = GraphSAGEEncoder(backend="auto")
    torch_encoder = GraphSAGEEncoder(backend="torch")
    assert not isinstance(dgl_encoder.layers[0], TorchSAGEConv)
    assert list(dgl_encoder.state_dict()) == list(torch_encoder.state_dict())
    torch_encoder.load_state_dict(dgl_encoder.state_dict())
    edges = random_edges(80, 300, isolated=5, seed=2)
    feat = torch.randn(80, 256)
    expected = dgl_encoder(feat, edges=edges)
    assert dgl_encoder.resolve_backend(feat.device) == "dgl" and len(dgl_calls) == 3
    assert torch.allclose(torch_encoder(feat, edges=edges), expected, atol=1e-5)
    graph = to_dgl_graph(edges, 80)
    assert torch.allclose(dgl_encoder(feat, graph=graph), expected, atol=1e-5)
    assert torch.allclose(torch_encoder(feat, graph=graph), expected, atol=1e-5)
    # relu between layers, none after the last: outputs take negative values
    assert (expected < 0).any()


def test_forcing_dgl_backend_on_torch_layers_fails_clearly():
    encoder = GraphSAGEEncoder(backend="torch")
    assert encoder.resolve_backend(torch.device("cpu")) == "torch"
    encoder.backend = "dgl"
    with pytest.raises(RuntimeError, match="dgl"):
        encoder.resolve_backend(torch.device("cpu"))


@pytest.mark.parametrize("bad", [torch.tensor([[0, 5]]), torch.tensor([[-1, 2]]),
                                 torch.tensor([0, 1, 2]), torch.tensor([[0.0, 1.0]])])
def test_malformed_edges_are_rejected(bad):
    with pytest.raises(ValueError):
        directed_edges(bad, 5)


def test_rejects_unknown_aggregator_and_backend():
    with pytest.raises(ValueError):
        GraphSAGEEncoder(aggregator="max")
    with pytest.raises(ValueError):
        GraphSAGEEncoder(backend="cuda")


def test_using_dgl_through_the_library_writes_nothing_in_the_home_folder(tmp_path):
    """Without DGLBACKEND, DGL's first import prints a notice and writes ~/.dgl/config.json;
    models.sage names the backend, so a library user's import does neither."""
    import os
    import subprocess
    import sys
    from pathlib import Path
    env = {k: v for k, v in os.environ.items() if k != "DGLBACKEND"}
    env["HOME"] = str(tmp_path)
    code = ("import torch; from models.sage import GraphSAGEEncoder; "
            "GraphSAGEEncoder(backend='dgl')(torch.zeros(3, 256), torch.tensor([[0, 1], [1, 2]]))")
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert not (tmp_path / ".dgl").exists() and "backend" not in done.stdout + done.stderr
