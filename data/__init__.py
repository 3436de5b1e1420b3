"""The data shipped with epvajax: synthetic bench recordings and the chapter-2 matrix.

This folder installs as the package ``epvajax.data`` (package data, read through
``importlib.resources``); use :func:`epvajax.shipped_data` and
:func:`epvajax.shipped_recordings` rather than paths next to a source checkout. What each
file is, and the bench CSV format, are in ``README.md`` beside this file.
"""
