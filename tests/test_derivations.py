"""Generated artifacts are never stale: their hashes match the manifest, and re-deriving reproduces them."""

import json

import pytest

from symslide.symbolic.export import MANIFEST, REPO, stale_entries


def test_manifest_matches_sources_and_artifacts():
    problems = stale_entries()
    assert not problems, "run `symslide derive`:\n" + "\n".join(problems)


def test_manifest_covers_every_artifact_on_disk():
    manifest = json.loads(MANIFEST.read_text())
    listed = {rel for entry in manifest.values() for rel in entry["artifacts"]}
    on_disk = {p.relative_to(REPO).as_posix() for p in (REPO / "symslide" / "model" / "data").glob("*.casadi")}
    on_disk |= {p.relative_to(REPO).as_posix() for p in (REPO / "symslide" / "model" / "generated").glob("*.py")
                if p.name != "__init__.py"}
    assert on_disk <= listed, f"artifacts no derivation writes: {sorted(on_disk - listed)}"


def test_stale_source_is_detected(tmp_path):
    manifest = json.loads(MANIFEST.read_text())
    name = next(iter(manifest))
    rel = next(iter(manifest[name]["sources"]))
    manifest[name]["sources"][rel] = "0" * 64
    assert any(rel in p for p in stale_entries(manifest))


@pytest.mark.slow
def test_rederiving_reproduces_every_artifact_byte_for_byte(derivations):
    for name, derivation in derivations.items():
        for rel, data in derivation.render().items():
            assert (REPO / rel).read_bytes() == data, f"{rel} differs from a fresh derivation ({name})"
