"""The paper's experiment on the twin: trial harness, operator script, metrics, campaign, report."""
