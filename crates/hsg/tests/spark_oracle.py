"""Oracle check of chiro-hsg's Spark-DSG output with the `spark-dsg` Python package.

Run after `CHIRO_HSG_ORACLE_DIR=<dir> cargo test -p chiro-hsg --test hsg write_oracle_files`:
    python crates/hsg/tests/spark_oracle.py <dir> <shared/data/scene-graphs>
"""
import json
import sys

import spark_dsg as dsg

out, data = sys.argv[1], sys.argv[2]

# The Matterport3D house as Spark-DSG: 1 building, 1 story, 10 rooms, 187 objects.
g = dsg.DynamicSceneGraph.load(f"{out}/mp3d_dsg.json")
layers = {name: g.get_layer(key.layer, key.partition).num_nodes() for name, key in g.layer_names.items()}
print("mp3d:", g.num_nodes(), "nodes", g.num_edges(), "edges", layers)
assert layers["BUILDINGS"] == 1 and layers["STORIES"] == 1, layers
assert layers["ROOMS"] == 10 and layers["OBJECTS"] == 187, layers
house = [l.split() for l in open(f"{data}/example_mp3d_scene.house") if l.startswith("O ")]
rooms = g.get_layer(dsg.DsgLayers.ROOMS)
assigned = 0
for rec in house:
    obj, region = int(rec[1]), int(rec[2])
    node = g.get_node(dsg.NodeSymbol("O", obj))
    if region >= 0:
        parent = node.get_parent()
        assert parent is not None and dsg.NodeSymbol(parent) == dsg.NodeSymbol("R", region), (obj, region)
        assigned += 1
print("mp3d: object-room assignments match the file for", assigned, "objects")

# The apartment after a trip through chiro: same nodes and edges as the original.
a = dsg.DynamicSceneGraph.load(f"{data}/apartment_dsg.json")
b = dsg.DynamicSceneGraph.load(f"{out}/apartment_roundtrip_dsg.json")
print("apartment:", a.num_nodes(), a.num_edges(), "->", b.num_nodes(), b.num_edges())
assert (a.num_nodes(), a.num_edges()) == (b.num_nodes(), b.num_edges()) == (296, 742)
for n in a.nodes:
    m = b.get_node(n.id.value)
    assert m.layer == n.layer and list(m.attributes.position) == list(n.attributes.position), n.id
for e in a.edges:
    assert b.has_edge(e.source, e.target), (e.source, e.target)
    assert abs(b.get_edge(e.source, e.target).info.weight - e.info.weight) < 1e-12
print("apartment: every node (layer, position) and edge (weight) kept")
print("spark_dsg oracle: OK")
