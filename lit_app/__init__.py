"""LIT's Streamlit viewer (app.py) and its matplotlib figures (figures.py, testable alone)."""
