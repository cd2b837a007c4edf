"""Text from outside is inert (issue 47, family 4), as a property over random strings: every terminal line auxrl
prints from data has no control character left (``orchestrator.rules.errors.inert``), and a report page whose store
holds random strings in every place a store's text reaches the page (a machine's params, the commit tag) has
the same structure as a page of plain values: no element, attribute or script comes from the data."""

from __future__ import annotations

import random
import re
from html.parser import HTMLParser

from orchestrator.rules.errors import inert

SPECIAL = ["<script>alert(1)</script>", "</td></tr></table>", "' onmouseover='x", '" autofocus onfocus="x', "&amp;",
           "&#x3c;", "<!--", "]]>", "\x1b]0;pwned\x07", "\x1b[2J", "\x9b31m", "\u202e", "\r", "\x00", "javascript:"]
ALPHABET = [chr(i) for i in range(0x00, 0x250)] + ["\u202a", "\u202e", "\u2066", "\u2069", "\u200f", "\ufeff"]
UNSAFE = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


def random_texts(seed: int, n: int) -> list[str]:
    rng = random.Random(seed)
    return ["".join(rng.choice(SPECIAL) if rng.random() < 0.15 else rng.choice(ALPHABET)
                    for _ in range(rng.randint(1, 40))) for _ in range(n)]


def test_inert_leaves_no_control_character_and_changes_nothing_else():
    for text in random_texts(0, 3000):
        made = inert(text)
        assert not UNSAFE.search(made), (text, made)
        assert "\n" not in inert(text.replace("\n", "")) and made.count("\n") == text.count("\n")
        if not UNSAFE.search(text):
            assert made == text
    assert inert("\x1b]0;owned\x07\x1b[2J\r") == "\\x1b]0;owned\\x07\\x1b[2J\\x0d"


class _Shape(HTMLParser):
    """A page's elements with their attribute names, in order, and its text."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.elements: list[tuple[str, tuple[str, ...]]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.elements.append((tag, tuple(name for name, _ in attrs)))

    def handle_data(self, data):
        self.text.append(data)


def _page(tmp_path, name: str, texts: list[str]) -> _Shape:
    from dashboards.report import build, close, write
    from orchestrator.tracking.readback import load_experiment
    from tests.test_report import BASE, log_run, new_grid

    folder = tmp_path / name
    folder.mkdir()
    uri, client, exp_id, parent = new_grid(folder, "inert", "name: inert\ngrid: {env: [Pendulum-v1], algo: [td3], "
                                           "aux: [none, fsp], seed: [0, 1]}\ntrain: {steps: 1000}\n")
    for i, (aux, seed) in enumerate((("none", 0), ("none", 1), ("fsp", 0), ("fsp", 1))):
        log_run(client, exp_id, parent, "Pendulum-v1", aux, seed, BASE * (1 + 0.1 * i),
                tags={"auxrl.commit": texts[4 * i]})
        run_id = client.search_runs([exp_id], f"tags.aux = '{aux}' and tags.seed = '{seed}'")[0].info.run_id
        for key, text in zip(("cpu_model", "cpu_isa", "precision_used"), texts[4 * i + 1:4 * i + 4], strict=True):
            client.log_param(run_id, key, text)
    report = build(load_experiment("inert", tracking_uri=uri), reps=100)
    try:
        write(report, folder / "report", title=f"auxrl report: {texts[-1]}")
    finally:
        close(report)
    shape = _Shape()
    shape.feed((folder / "report" / "index.html").read_text())
    return shape


def test_a_report_page_has_the_same_structure_whatever_text_its_store_holds(tmp_path):
    plain = _page(tmp_path, "plain", [f"value{i}" for i in range(17)])
    for seed in (1, 2, 3):
        texts = [t.replace("\x00", "") for t in random_texts(seed, 17)]  # a NUL is refused by the store itself
        texts = [t or "empty" for t in texts]
        hostile = _page(tmp_path, f"random{seed}", texts)
        assert hostile.elements == plain.elements  # no element or attribute from the data
        page_text = "".join(hostile.text)
        assert texts[-1].strip() in page_text  # the title: shown as text, whole
