"""benchmarks/ablation.py: the variants it trains, their scaled sizes, the paper's table and
the verdict on each of the paper's orderings (from a results file, no training)."""

import pytest
from scripts import load_script

from minkunext.training.config import PRESETS


@pytest.fixture(scope="module")
def ablation():
    return load_script("benchmarks/ablation.py")


def test_every_step_of_the_paper_in_its_order(ablation):
    assert ablation.variants() == ["g1.1", "g1.2", "g1.3", "g2.1", "g2.2", "g3.1", "g3.2", "g4",
                                   "r1", "r2", "r3.1", "r3.2", "r4", "r5.1", "r5.2", "r5.3"]


def test_the_final_step_at_quarter_width_is_the_demo_network(ablation):
    demo = PRESETS["demo"].model_options
    got = ablation.scaled_options("r5.3", 0.25, demo["descriptor_dim"], demo["init"])
    assert got == {"planes": tuple(demo["planes"]), "init_dim": demo["init_dim"],
                   "descriptor_dim": demo["descriptor_dim"], "init": demo["init"]}
    # G2.1's decoder (128, 128, 128, 128) at a tenth, never below 4 channels
    assert ablation.scaled_options("g2.1", 0.1, None, None)["planes"] == (4, 6, 13, 26, 13, 13,
                                                                          13, 13)
    # --block-option: replaces one entry of the variant's own block options, keeps the rest
    r32 = ablation.scaled_options("r3.2", 0.25, None, None,
                                  ablation.parse_block_options(["norm=layer"]))
    assert r32["block_options"] == {"first_kernel": 3, "expansion": 4, "norm": "layer",
                                    "activation": "gelu"}
    assert ablation.parse_block_options(["expansion=2", "norm=batch"]) == {"expansion": 2,
                                                                           "norm": "batch"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        ablation.parse_block_options(["norm"])
    with pytest.raises(ValueError, match=r"--block-option 'norm=\[layer': value is not valid YAML"):
        ablation.parse_block_options(["norm=[layer"])


def test_table_and_verdicts_from_paired_differences(ablation):
    def method(ar1):
        return {"ar@1": ar1, "ar@1_ci": [ar1 - 1, ar1 + 1], "ar@1%": ar1 + 5}
    res = {"methods": {"G1.1": method(40.0), "G1.3": method(45.0), "G2.2": method(44.0),
                       "R5.3": method(50.0)},
           "paired": [{"a": "G1.1", "b": "G1.3", "ar@1": -5.0, "ar@1_ci": [-7.0, -3.0]},
                      {"a": "G1.3", "b": "G2.2", "ar@1": 1.0, "ar@1_ci": [-0.5, 2.5]},
                      {"a": "G1.1", "b": "R5.3", "ar@1": -10.0, "ar@1_ci": [-12.0, -8.0]},
                      {"a": "G1.3", "b": "R5.3", "ar@1": -5.0, "ar@1_ci": [-6.0, -4.0]},
                      {"a": "G2.2", "b": "R5.3", "ar@1": -6.0, "ar@1_ci": [-7.5, -4.5]}]}
    labels = {"g1.1": "G1.1", "g1.3": "G1.3", "g2.2": "G2.2", "r5.3": "R5.3"}
    meta = {s: {"parameters": 2_000_000, "training_s": 120.0} for s in labels}
    text = ablation.ablation_markdown(res, labels, meta)
    rows = {line.split(" | ")[0]: line for line in text.splitlines() if line.startswith("| ")}
    assert "| 92.2 | 40.0 [39.0, 41.0] | 45.0 | -10.0 [-12.0, -8.0] | 2.00 M | 2.0 |" in rows["| G1.1"]
    assert "| 97.5 | 50.0 [49.0, 51.0] | 55.0 | - |" in rows["| R5.3"]
    # G1.1 -> G1.3: better minus worse = +5 [3, 7] holds; G1.3 -> G2.2: -1 [-2.5, 0.5] undecided
    assert rows["| G1.1 -> G1.3"].endswith("| +5.0 [+3.0, +7.0] | holds |")
    assert rows["| G1.3 -> G2.2"].endswith("| -1.0 [-2.5, +0.5] | undecided |")
    assert ablation.verdict(-3.0, (-4.0, -2.0)) == "reversed"
    assert not any(k.startswith("| G2.2 -> G3.2") for k in rows)  # G3.2 was not trained
    assert text.startswith("| ID |")  # the paper's variants: no warning line
    swapped = ablation.ablation_markdown(dict(res, block_options={"norm": "layer"}), labels, meta)
    assert swapped.startswith("Every variant trained with its block options changed "
                              "(norm=layer): these are not the paper's variants.\n\n| ID |")
    lone = ablation.ablation_markdown(res, {"g1.1": "G1.1", "r5.3": "R5.3"}, meta)
    assert lone.rstrip().endswith("(no step of the paper's path has both of its variants trained)")
