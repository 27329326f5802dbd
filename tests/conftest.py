import os

# No downloads at test time (Meshcat on localhost stays allowed): a stray package://drake_models/... fails loudly.
os.environ.setdefault("DRAKE_ALLOW_NETWORK", "meshcat")
