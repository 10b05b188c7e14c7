"""The release card's lines on the specular and normal maps follow the records (review of issue 20's ``--normals
auto``): the specular line counts the scans whose ``maps.specular_albedo`` is estimated and names the default
``MaterialParams`` for the others; the normal line names the views' highlights only where a scan has both maps
estimated; the ``auto`` rule sentence only where some scan asked ``auto``."""

from __future__ import annotations

from nersemble_scan.normal_detail import NormalDetailConfig
from nersemble_scan.release import _card, resolve_normals
from renderers.material import MaterialParams

EST_SPEC = "estimated (GGX lobe fitted to the views' view-dependent signal under the fitted light, roughness 0.31)"
DEF_SPEC = "default (1.0 x material.specular_f0 = 0.028)"
EST_NORMAL = "estimated (tangent-space detail from the shading left in the albedo under the fitted light)"
FLAT_NORMAL = "geometry (flat tangent-space map; shading normals are the mesh's)"


def _records(spec: list[str], normal: list[str], asked: str = "auto") -> list[dict]:
    cfg = NormalDetailConfig()
    out = []
    for i, (sp, nm) in enumerate(zip(spec, normal, strict=True), 1):
        choice = resolve_normals(asked, "env", 1e-4 if nm == EST_NORMAL else 5e-3, 1e-4, cfg)
        out.append({"scan_id": f"nersemble_{i:03d}", "maps": {"specular_albedo": sp, "normal": nm},
                    "normals": choice.to_json()})
    return out


def _line(card: str, head: str) -> str:
    (line,) = [x for x in card.splitlines() if x.startswith(f"- **{head}**")]
    return line


def test_the_specular_line_counts_the_estimated_scans_and_names_the_default():
    m = MaterialParams()
    default = f"1.0 × F0 {m.specular_f0:g}, roughness {m.specular_roughness:g}"
    mixed = _line(_card(_records([EST_SPEC, DEF_SPEC, EST_SPEC], [FLAT_NORMAL] * 3), {}, [], []), "Specular albedo")
    assert "estimated in 2 of 3 scans" in mixed and f"in the others the documented default {default}" in mixed
    none = _line(_card(_records([DEF_SPEC] * 2, [FLAT_NORMAL] * 2), {}, [], []), "Specular albedo")
    assert "estimated" not in none and f"the documented default {default}" in none
    every = _line(_card(_records([EST_SPEC] * 2, [FLAT_NORMAL] * 2), {}, [], []), "Specular albedo")
    assert "estimated in 2 of 2 scans" in every and "default" not in every


def test_the_normal_lines_name_the_highlights_and_the_auto_rule_only_where_they_apply():
    with_hl = _line(_card(_records([EST_SPEC, DEF_SPEC], [EST_NORMAL, FLAT_NORMAL]), {}, [], []), "Normal map")
    assert "the views' highlights" in with_hl
    without = _line(_card(_records([DEF_SPEC, EST_SPEC], [EST_NORMAL, FLAT_NORMAL]), {}, [], []), "Normal map")
    assert "estimated in the scans" in without and "highlights" not in without  # the estimated one has no lobe
    auto = _line(_card(_records([DEF_SPEC] * 2, [FLAT_NORMAL] * 2), {}, [], []), "Normal map mode")
    assert "`--normals auto` (the default) estimates" in auto
    flat = _line(_card(_records([DEF_SPEC] * 2, [FLAT_NORMAL] * 2, asked="flat"), {}, [], []), "Normal map mode")
    assert "flat (given) in 2 scan(s)" in flat and "--normals auto" not in flat
