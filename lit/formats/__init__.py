"""Files: opening every format LIT reads, writing outputs atomically, the trust policy for pickles, and the
weighted layers each format holds (what A.4 reads). Imports only the basics (lit.errors, lit.significance,
lit.families, lit.models, lit.onnx.access/rewrites); user_code.py, which reshapes a user's model to a plan, also lit.apply.
"""
