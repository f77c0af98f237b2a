"""The documentation lists what the code has: every `dmgdp` command in the README's table, every
shipped sweep config in the docs, every node parameter in the node's page, and the README stays short."""

from __future__ import annotations

import re

from tests.helpers import ROOT


def _commands() -> set[str]:
    from dmgdp_tools.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = set(sub.choices) - {"bench"}
    bench = next(a for a in sub.choices["bench"]._actions if a.dest == "bench")
    return names | {f"bench {b}" for b in bench.choices}


def test_the_readme_table_lists_every_command():
    readme = (ROOT / "README.md").read_text()
    table = [line for line in readme.splitlines() if line.startswith("| `")]
    listed = set()
    for line in table:
        cell = re.split(r"(?<!\\)\|", line)[1]
        for code in re.findall(r"`([^`]+)`", cell):
            words = code.split()
            if words and words[0] == "bench":
                listed |= {f"bench {b}" for b in words[1].replace("\\", "").split("|")}
            elif words:
                listed.add(words[0])
    missing = sorted(_commands() - listed)
    assert not missing, f"README's command table lacks {missing}"


def test_the_docs_list_every_shipped_sweep_config():
    from dmgdp_tools.sweep import shipped_sweeps

    docs = (ROOT / "docs" / "sweeps-and-benchmarks.md").read_text()
    missing = [name for name in shipped_sweeps() if f"| `{name}` |" not in docs]
    assert not missing, f"docs/sweeps-and-benchmarks.md lacks {missing}"


def test_the_node_page_lists_every_parameter_with_its_default_and_description():
    from dmgdp_runtime.node_params import PolicyNodeParameters

    page = (ROOT / "docs" / "node.md").read_text()
    rows = {m.group(1): (m.group(2), m.group(3))
            for m in re.finditer(r"^\| `(\w+)` \| `([^`]*)` \| (.*) \|$", page, re.M)}
    for f in PolicyNodeParameters.fields():
        assert f.name in rows, f"docs/node.md lacks parameter {f.name}"
        default, what = rows[f.name]
        assert default == repr(PolicyNodeParameters.default(f.name)), f.name
        doc = f.metadata["doc"]
        # a placeholder left unformatted (a missing f prefix) reaches `ros2 param describe` as braces
        assert not re.search(r"\{\w*\}", doc), f"{f.name}'s description has an unformatted {{...}}: {doc!r}"
        assert what == doc.replace("|", "\\|"), f"docs/node.md's description of {f.name} is not the node's"


def test_the_readme_is_short_and_no_source_file_is_long():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200
    long = [str(p.relative_to(ROOT)) for pkg in ("dmgdp_runtime", "dmgdp_core", "export", "dmgdp_tools",
                                                  "dmgdp_ros", "sim_bridge")
            for p in (ROOT / pkg).rglob("*.py") if len(p.read_text().splitlines()) > 450]
    assert not long, f"over 450 lines: {long}"


def test_the_model_card_pins_every_shipped_model_and_the_demo_serves_one_of_them():
    """Each file in models/ has its sha256 in the model card (a re-export without a card update fails
    here), and the Makefile's demo model and the node's example parameters name shipped files."""
    import hashlib

    import onnx
    import yaml

    from dmgdp_runtime import contract as C

    card = (ROOT / "models" / "halfcheetah-medium.md").read_text()
    unlisted = [p.name for p in sorted((ROOT / "models").glob("*.onnx"))
                if hashlib.sha256(p.read_bytes()).hexdigest() not in card]
    assert not unlisted, f"model files whose sha256 the model card does not give: {unlisted}"
    makefile = (ROOT / "Makefile").read_text()
    demo = re.search(r"^MODEL \?= (\S+)$", makefile, re.M).group(1)
    source = re.search(r"^SOURCE_MODEL \?= (\S+)$", makefile, re.M).group(1)  # what make bench quantizes
    meta = {p.key: p.value for p in onnx.load(str(ROOT / demo)).metadata_props}
    if meta.get(C.META_PRECISION, "fp32") != "fp32":
        assert meta[C.META_SOURCE_MODEL_SHA256] == hashlib.sha256((ROOT / source).read_bytes()).hexdigest()
    else:
        assert source == demo
    params = yaml.safe_load((ROOT / "dmgdp_ros" / "config" / "policy_node.yaml").read_text())["/**"]["ros__parameters"]
    for path in (demo, params["model_path"]):
        assert (ROOT / path).is_file(), path
        assert f"`{path.removeprefix('models/')}`" in card, f"{path} is served but the model card does not describe it"
