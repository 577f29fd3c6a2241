"""How the library uses the machine it runs on: CPU thread counts on shared machines (``threads``)."""
