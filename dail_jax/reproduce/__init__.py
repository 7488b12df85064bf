"""The paper's experiments end to end: ``python -m experiments.reproduce`` (docs/REPRODUCE.md).

pipeline    the scales, the stage graph (demos -> training -> evaluation -> attention), claims
            and their computed verdicts, and the RESULTS.md report
"""
