"""The closed loop and its integration: vector field, communication, noise, mismatch, `simulate`."""
