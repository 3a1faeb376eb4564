"""Small helpers used by every stage: fd-level solver-output capture and progress reporting.
Imports nothing else of edopt.
"""
