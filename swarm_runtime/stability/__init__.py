"""ISS and δISS certificates of GGNN layers (Theorems 1–4) and the training regularizer Π."""
