"""Figures (matplotlib, PNG) and the HTML report."""
