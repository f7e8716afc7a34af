"""The layer picture, the package map and the services picture of docs/architecture.md, from the code.

The imports are the ones `test_layering.py` parses (every .py file, with `ast`; function-local and
type-only imports included). An arrow is one importing module and one imported module of ours;
the picture counts them between the layers, the map between packages (a package is a module's
first two names: `shared.world`, `services.bus`, `crossllm.cli`).

The services picture is drawn from the topic registry (`contracts.registry.TOPICS`): one arrow
per producer → consumer pair, labelled with the models that travel on it (a query's in italics).
Consumers in `UNDRAWN` (the live view, "anyone") and the producer "every service" are left out of
the picture and listed under it, so it stays readable.

`python -m tests.contract.architecture` writes all three between their markers in docs/architecture.md;
`tests/contract/test_docs.py` fails when what is there differs from what this would write.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

from contracts.registry import TOPICS, Topic
from tests.contract import test_layering as layering
from tests.helpers import REPO

PAGE = Path("docs") / "architecture.md"
LAYERS = ("crossllm", "services", "shared", "contracts")  # top to bottom: each imports only below it
ROLE = {
    "crossllm": "the tool: the crossllm command",
    "services": "the processes and their plumbing",
    "shared": "the pure core: no I/O",
    "contracts": "the wire vocabulary",
}
MARKERS = {
    "layers": ("<!-- layers:start -->", "<!-- layers:end -->"),
    "packages": ("<!-- packages:start -->", "<!-- packages:end -->"),
    "services": ("<!-- services:start -->", "<!-- services:end -->"),
}
REGENERATE = "python -m tests.contract.architecture"


def package_of(module: str) -> str:
    return ".".join(module.split(".")[:2])


def arrows() -> Counter[tuple[str, str]]:
    """(importing module, imported module) -> 1 for every pair of our modules with an import between."""
    pairs: Counter[tuple[str, str]] = Counter()
    for source in layering.PROJECT_SOURCES:
        for imp in layering.IMPORTS[source]:
            target = layering.module_of(imp, layering.PROJECT_MODULES)
            if target in layering.PROJECT_MODULES and target != source.module:
                pairs[(source.module, target)] = 1
    return pairs


def layer_arrows() -> Counter[tuple[str, str]]:
    out: Counter[tuple[str, str]] = Counter()
    for a, b in arrows():
        la, lb = a.split(".")[0], b.split(".")[0]
        if la != lb:
            out[(la, lb)] += 1
    return out


def upward(counts: Counter[tuple[str, str]]) -> list[tuple[str, str]]:
    """Layer arrows that point up the stack (the layering test forbids each of them)."""
    return [(a, b) for a, b in counts if LAYERS.index(b) < LAYERS.index(a)]


def layer_diagram() -> str:
    modules: dict[str, set[str]] = {layer: set() for layer in LAYERS}
    for source in layering.PROJECT_SOURCES:
        top, _, rest = source.module.partition(".")
        if rest:
            modules[top].add(rest.split(".")[0])
    counts = layer_arrows()
    lines = ["```mermaid", "flowchart TB"]
    for layer in LAYERS:
        names = sorted(n for n in modules[layer] if not n.startswith("_"))
        rows = [" · ".join(names[i : i + 3]) for i in range(0, len(names), 3)]
        n = sum(1 for s in layering.PROJECT_SOURCES if s.module.split(".")[0] == layer)
        label = "<br/>".join([f"<b>{layer}/</b>", ROLE[layer], f"{n} modules", *rows])
        lines.append(f'    {layer}["{label}"]')
    for (a, b), n in sorted(counts.items(), key=lambda kv: (LAYERS.index(kv[0][0]), LAYERS.index(kv[0][1]))):
        lines.append(f'    {a} -- "{n} import{"s" if n != 1 else ""}" --> {b}')
    lines.append("```")
    return "\n".join(lines) + "\n"


def package_table() -> str:
    """One table per layer: each package, its modules, and the packages of ours it imports (×N: N
    arrows). A layer's own `__init__` is left out when it imports nothing."""
    pairs = arrows()
    sizes = Counter(package_of(s.module) for s in layering.PROJECT_SOURCES)
    imports: dict[str, Counter[str]] = {p: Counter() for p in sizes}
    for a, b in pairs:
        pa, pb = package_of(a), package_of(b)
        if pa != pb:
            imports[pa][pb] += 1
    out: list[str] = []
    for layer in LAYERS:
        rows = sorted(p for p in sizes if p.split(".")[0] == layer and (p != layer or imports[p]))
        out += [f"**{layer}/**", "", "| package | modules | imports |", "|---|---:|---|"]
        for package in rows:
            used = ", ".join(
                f"`{p}`" + (f" ×{n}" if n > 1 else "")
                for p, n in sorted(
                    imports[package].items(), key=lambda kv: (LAYERS.index(kv[0].split(".")[0]), kv[0])
                )
            )
            name = package.partition(".")[2] or package
            out.append(f"| **{name}** | {sizes[package]} | {used or '–'} |")
        out.append("")
    return "\n".join(out)


# The services picture: each party of the registry -> its node (id, label); the launcher and
# `crossllm stop` are both the tool, so they share one.
PARTIES = {
    "world": ("world", "<b>world</b><br/>poses, ticks, rounds"),
    "robot": ("robot", "<b>robot ×N</b><br/>policy, DQN, UCB1"),
    "board": ("board", "<b>board</b><br/>B^k"),
    "metrics": ("metrics", "<b>metrics</b><br/>rows, commits"),
    "launcher": ("tool", "<b>the tool</b><br/>crossllm run's launcher,<br/>crossllm stop"),
    "crossllm stop": ("tool", "<b>the tool</b><br/>crossllm run's launcher,<br/>crossllm stop"),
}
UNDRAWN = {
    "watch": "`crossllm watch` (the live view) listens to",
    "anyone": "any client may read",
    "every service": "every service publishes",
}
# Not on the bus, so not in the registry: the robots' LLMs and the run directory.
OFF_BUS = (
    '    llm["<b>LLM</b><br/>llm-stub, local-llm<br/>or any OpenAI-compatible"]',
    '    out[("run directory")]',
    '    robot <-- "HTTP chat completions" --> llm',
    '    metrics -- "files" --> out',
)


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def _label(topic: Topic) -> str:
    """The model on the wire; a query by its request (its reply is in the topic map), in italics."""
    name = topic.model.__name__
    return f"<i>{name}</i>" if topic.kind == "query" else name


def topic_edges() -> dict[tuple[str, str], list[str]]:
    """(producer node, consumer node) -> the models on that arrow, in registry order."""
    edges: dict[tuple[str, str], list[str]] = {}
    for topic in TOPICS:
        for consumer in _names(topic.consumers):
            if topic.producer in PARTIES and consumer in PARTIES:
                pair = (PARTIES[topic.producer][0], PARTIES[consumer][0])
                models = edges.setdefault(pair, [])
                if _label(topic) not in models:
                    models.append(_label(topic))
    return edges


def undrawn() -> dict[str, list[str]]:
    """What the picture leaves out: for each of `UNDRAWN`, the models it receives (or sends, with
    their consumers)."""
    out: dict[str, list[str]] = {who: [] for who in UNDRAWN}
    for topic in TOPICS:
        name = topic.model.__name__
        for who in UNDRAWN:
            if topic.producer == who:
                out[who].append(f"`{name}` (to {topic.consumers})")
            elif who in _names(topic.consumers):
                out[who].append(f"`{name}`")
    return out


def services_diagram() -> str:
    unknown = {p for t in TOPICS for p in [t.producer, *_names(t.consumers)]} - set(PARTIES) - set(UNDRAWN)
    if unknown:
        raise ValueError(f"the registry names parties the services picture does not know: {sorted(unknown)}")
    lines = ["```mermaid", '%%{init: {"themeVariables": {"fontSize": "20px"}}}%%', "flowchart TB"]
    lines += [f'    {node}["{label}"]' for node, label in dict(PARTIES.values()).items()]
    lines += OFF_BUS[:2]
    for (producer, consumer), models in topic_edges().items():
        label = "<br/>".join(models)  # one a line: a narrow picture is drawn larger
        lines.append(f'    {producer} -- "{label}" --> {consumer}')
    lines += OFF_BUS[2:]
    lines.append("```")
    lines.append("")
    for who, models in undrawn().items():
        if models:
            lines.append(f"- Not drawn: {UNDRAWN[who]} {', '.join(models)}.")
    return "\n".join(lines) + "\n"


def sections() -> dict[str, str]:
    return {"layers": layer_diagram(), "packages": package_table(), "services": services_diagram()}


def with_sections(page: str) -> str:
    """The page with every generated section between its markers (a marker missing is an error)."""
    for name, body in sections().items():
        start, end = MARKERS[name]
        i, j = page.find(start), page.find(end)
        if i < 0 or j < i:
            raise ValueError(f"{PAGE} lacks {start} ... {end}")
        page = page[: i + len(start)] + "\n" + body + page[j:]
    return page


def main() -> int:
    path = REPO / PAGE
    page = path.read_text(encoding="utf-8")
    new = with_sections(page)
    if new != page:
        path.write_text(new, encoding="utf-8")
        print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
