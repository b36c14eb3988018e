"""Gain tuning: `tune`, its compiled losses and gradients."""
