"""scripts/mutants.py's list stays true to the code: every mutant's edit applies exactly once and leaves a
file that compiles, and every test it names exists. (Running the mutants is long and not part of CI:
`python scripts/mutants.py`, README "Fresh machine: two commands".)"""

from __future__ import annotations

import re

from helpers import REPO, load_script


def load_mutants():
    return load_script("mutants").MUTANTS


def test_every_mutant_applies_once_compiles_and_names_existing_tests():
    mutants = load_mutants()
    assert len(mutants) >= 12 and len({m.name for m in mutants}) == len(mutants)
    for m in mutants:
        text = (REPO / m.file).read_text()
        assert text.count(m.old) == 1, f"{m.name}: the edited text occurs {text.count(m.old)} times in {m.file}"
        assert m.new != m.old
        compile(text.replace(m.old, m.new), m.file, "exec")  # the mutant still runs as Python
        assert m.tests, m.name
        for node in m.tests:
            path, name = node.split("::")
            func = name.split("[")[0]
            assert re.search(rf"^def {func}\(", (REPO / path).read_text(), re.M), f"{m.name}: no test {node}"
