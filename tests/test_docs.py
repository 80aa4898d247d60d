"""The API reference builds (scripts/docs.sh, pdoc), shows every public name, and has no broken links."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import varp_jax

REPO = Path(__file__).resolve().parents[1]
# links pdoc makes to private classes it does not document (make_vlm_labeller's return annotation
# is the private base class of the VLM labellers); anything else that does not resolve fails
KNOWN_PRIVATE_TARGETS = ("_VLMLabellerBase",)


def test_api_reference_builds_with_every_public_name_and_no_broken_links(tmp_path: Path) -> None:
    out = tmp_path / "site"
    proc = subprocess.run(["bash", str(REPO / "scripts" / "docs.sh"), str(out)], capture_output=True,
                          text=True, timeout=170)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    pkg = (out / "varp_jax.html").read_text()
    missing = [n for n in varp_jax.__all__ if f'id="{n}"' not in pkg]
    assert not missing, f"public names without an entry on the package page: {missing}"
    for page in ("envs.html", "reward_model.html", "train.html", "labelling/vlm.html", "sketch.html"):
        assert (out / "varp_jax" / page).is_file(), page
    assert "RewardConfig.net" in (out / "varp_jax" / "reward_model.html").read_text()
    ids = {f.resolve(): set(re.findall(r'id="([^"]+)"', f.read_text())) for f in out.rglob("*.html")}
    broken = []
    for f in out.rglob("*.html"):
        for href in re.findall(r'href="([^"]+)"', f.read_text()):
            if href.startswith(("http://", "https://", "data:", "mailto:")):
                continue
            path, _, anchor = href.partition("#")
            target = (f.parent / path).resolve() if path else f.resolve()
            if target.suffix != ".html":
                continue
            if target not in ids or (anchor and anchor not in ids[target]):
                if not anchor.startswith(KNOWN_PRIVATE_TARGETS):
                    broken.append(f"{f.relative_to(out)} -> {href}")
    assert not broken, "broken links in the API reference:\n" + "\n".join(sorted(set(broken)))


def test_readme_is_built_from_its_parts_and_its_local_links_resolve(tmp_path: Path) -> None:
    """README.md is what docs/readme/build.sh makes of the section files, and every relative link
    or image in it points to a file of the repository (the section files are written for the root)."""
    readme = (REPO / "README.md").read_text()
    work = tmp_path / "repo"
    (work / "docs").mkdir(parents=True)
    subprocess.run(["cp", "-r", str(REPO / "docs" / "readme"), str(work / "docs")], check=True)
    subprocess.run(["bash", str(work / "docs" / "readme" / "build.sh")], check=True, capture_output=True)
    assert (work / "README.md").read_text() == readme, "README.md is stale: run bash docs/readme/build.sh"
    links = re.findall(r"\]\(([^)\s]+)\)", readme)
    local = [u.split("#")[0] for u in links if not u.startswith(("http://", "https://", "#", "mailto:"))]
    assert local, "expected the README to link local files (the sketch pictures)"
    missing = [u for u in local if not (REPO / u).exists()]
    assert not missing, f"README links to files that do not exist: {missing}"
