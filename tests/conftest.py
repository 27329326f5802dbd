import os

# No downloads at test time: a stray package://drake_models/... fails loudly instead of fetching.
os.environ.setdefault("DRAKE_ALLOW_NETWORK", "none")
