"""report.html on made-up reports: warnings and the needs-review banner come before the
pictures, pictures only for published files, everything escaped, nothing crashes on a
report missing sections."""

from __future__ import annotations

from html.parser import HTMLParser

from anatomorph.tasks.store import Store
from anatomorph.tasks.target.export.publish import publish, report_html


class _Page(HTMLParser):
    """Tags, image sources, link targets and text of a page."""

    def __init__(self, text: str):
        super().__init__(convert_charrefs=True)
        self.tags: list[str] = []
        self.imgs: list[str] = []
        self.hrefs: list[str] = []
        self.text: list[str] = []
        self.feed(text)
        self.close()

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a.get("src"))
        if tag == "a":
            self.hrefs.append(a.get("href"))
        if tag in ("link", "script"):  # nothing external, nothing run
            raise AssertionError(f"<{tag}> in the page")

    def handle_data(self, data):
        self.text.append(data)


ALL_PICTURES = ["analysis.png", "curves.png", "curves_2d.png", "surface.png", "model/preview.png"]


def _report(needs_review: bool = True) -> dict:
    return {
        "name": "head_a", "input": "/scans/head_a.ply", "seconds": 12.5,
        "steps": [{"step": "ingest", "status": "ran", "seconds": 0.25, "why": "not in the cache"},
                  {"step": "curves", "status": "reused", "seconds": 0.01, "why": ""}],
        "orientation": {"confidence": 0.93, "scale_to_template": 0.01},
        "landmark_confidence": {"nose_tip": 0.9, "chin": 0.31, "alar_left": 0.56},
        "analysis": {"confidence": 0.42, "threshold": 0.6, "needs_review": needs_review,
                     "parts": {"agreement": 0.3, "symmetry": 0.95},
                     "warnings": ["the detector puts the nose_tip 9 mm off the rules'"]},
        "curves": {"curves": {"jaw_left": {"points": 40, "confidence": 0.7}},
                   "warnings": {"jaw_right": "longer than 2.5 times the template's"}},
        "export_model": {"tets": {"n_inverted": 0}, "warnings": ["the skin crosses itself at 3 triangles"]},
        "remesh": {"quality": {"n_inverted": 2, "n_tets": 14000,
                               "min_dihedral_deg": {"min": 4.25, "median": 37.0}},
                   "attempts": [{"edge_length_m": 0.016, "warnings": ["retried coarser"]}]},
        "volume_morph": {"samples": list(range(5000))},
    }


def test_warnings_and_banner_come_before_the_pictures():
    page = report_html(_report(), files=ALL_PICTURES)
    first_img = page.index("<img")
    for text in ("the detector puts the nose_tip 9 mm off the rules", "jaw_right: longer than 2.5 times",
                 "the skin crosses itself at 3 triangles", "retried coarser", "NEEDS REVIEW"):
        assert text in page, text
        assert page.index(text) < first_img, text
    # each warning names the section it came from
    box = page[page.index("id='warnings'"):first_img]
    for where in ("analysis", "curves", "export_model", "remesh.attempts.0"):
        assert f"<span class='where'>{where}</span>" in box, where
    # and the key figures come after the pictures, the steps after those
    assert first_img < page.index("key figures") < page.index("<h2 id='steps'")


def test_needs_review_banner_iff_needs_review():
    page = report_html(_report(needs_review=True), files=ALL_PICTURES)
    assert page.count("NEEDS REVIEW") == 1
    banner = page[page.index("NEEDS REVIEW"):page.index("</div>", page.index("NEEDS REVIEW"))]
    assert "0.42" in banner and "0.6" in banner
    assert "NEEDS REVIEW" not in report_html(_report(needs_review=False), files=ALL_PICTURES)
    no_analysis = _report()
    del no_analysis["analysis"]
    assert "NEEDS REVIEW" not in report_html(no_analysis, files=ALL_PICTURES)


def test_images_only_for_published_files_and_relative():
    page = _Page(report_html(_report(), files=["curves.png", "model/preview.png", "head.ply", "model/skin.ply"]))
    assert page.imgs == ["curves.png", "model/preview.png"]
    assert "head.ply" in page.hrefs  # every published file is linked, none shown as a picture
    page = _Page(report_html(_report(), files=ALL_PICTURES))
    assert page.imgs == ALL_PICTURES  # page order
    assert not any(s.startswith(("/", "file:", "http")) for s in page.imgs)
    assert _Page(report_html(_report())).imgs == []  # the old call: no files, no pictures


def test_key_figures():
    page = report_html(_report(), files=())
    figures = page[page.index("key figures"):page.index("<h2 id='steps'")]
    assert "0.93" in figures                          # orientation
    assert "0.42" in figures and "threshold 0.6" in figures
    assert "agreement" in figures and "symmetry" in figures
    assert "chin 0.31" in figures and "alar_left" not in figures and "nose_tip" not in figures
    assert "2 inverted of 14000" in figures and "4.25" in figures


def test_long_lists_are_cut():
    page = report_html(_report())
    assert "4999" not in page and "more (5000 in all)" in page
    assert len(page) < 20000


def test_hostile_names_are_escaped():
    evil = "<script>alert('x')</script> & \"q\""
    rep = {"name": evil, "input": f"/scans/{evil}.ply",
           "steps": [{"step": evil, "status": evil, "seconds": 1.0, "why": evil}],
           evil: {evil: [evil, {evil: evil}]},
           "curves": {"warnings": {evil: evil}},
           "analysis": {"needs_review": True, "confidence": evil, "threshold": evil, "warnings": [evil]}}
    page_text = report_html(rep, files=[f"{evil}.ply", "curves.png"])
    assert "<script" not in page_text and "alert('x')" not in page_text
    page = _Page(page_text)  # raises on a <script> tag
    assert evil in "".join(page.text)  # shown, as text
    assert f"{evil}.ply" not in page.hrefs and "%3Cscript%3E" in "".join(page.hrefs)
    assert set(page.tags) <= {"html", "head", "meta", "title", "style", "body", "h1", "h2", "p", "code",
                              "div", "span", "ul", "ol", "li", "figure", "a", "img", "figcaption", "b",
                              "br", "table", "tr", "th", "td", "details", "summary", "pre"}


def test_minimal_and_odd_reports_do_not_crash():
    for rep in ({}, {"name": "x"}, {"steps": [{"step": "ingest"}], "analysis": None},
                {"analysis": {"needs_review": True}, "orientation": "?", "remesh": {"quality": None},
                 "landmark_confidence": {"a": None}, "warnings": None, "curves": {"warnings": "one"}},
                {"seconds": float("nan"), "edited": {"landmarks": ["nose_tip"]}, "edit_notes": ["moved"]}):
        page = report_html(rep)
        assert page.startswith("<!doctype html>") and page.rstrip().endswith("</html>")
        _Page(page)
    assert "NEEDS REVIEW" in report_html({"analysis": {"needs_review": True}})
    assert "no warnings" in report_html({"curves": {"warnings": {}}})
    assert "one" in report_html({"curves": {"warnings": "one"}}).split("<h2 id='")[0]


def test_publish_writes_a_page_showing_what_it_published(tmp_path):
    store = Store(tmp_path / "cache")
    png = store.put_bytes(b"\x89PNG fake", "png", "png")
    ply = store.put_bytes(b"ply\n", "file", "ply")
    rep = {"name": "t", "input": "t.ply", "landmark_confidence": {"chin": 0.2}}
    out = publish(store, tmp_path / "out", "t", {"curves.png": png, "head.ply": ply}, rep)
    page = (out / "report.html").read_text()
    assert _Page(page).imgs == ["curves.png"] and (out / "curves.png").exists()
    assert "chin 0.2" in page
