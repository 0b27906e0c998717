"""Training and prediction: `tacocc-train` and `tacocc-predict`."""
