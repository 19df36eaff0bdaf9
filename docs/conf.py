"""Sphinx configuration of the torchrl_safe docs."""

project = "torchrl_safe"
author = "the torchrl_safe developers"
copyright = "2026, the torchrl_safe developers"

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    # ships MathJax and copies it into _static/mathjax, so that the pages render their
    # formulas with no network (opened from the build folder, on a plane, on CI's browser)
    "sphinx-mathjax-offline",
    "sphinx.ext.viewcode",
]
# SVG output: the glyphs are drawn from paths inside the script, so no web font has to be
# fetched, which browsers may refuse for pages opened from file:// URLs
mathjax_path = "mathjax/tex-svg.js"
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "scripts"]
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 3
autodoc_member_order = "bysource"
autodoc_typehints = "description"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
html_theme = "furo"
html_static_path = ["_static"]
html_title = "torchrl_safe"


def setup(app):
    # sphinx-mathjax-offline points mathjax_path at its CHTML build in its own setup, which
    # runs before this one and would win over a plain setting above: pick the SVG build
    app.config.mathjax_path = mathjax_path
