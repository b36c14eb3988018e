"""The paper's experiments: scenarios, `nejax reproduce`, figures."""
