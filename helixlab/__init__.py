"""helixlab from Python: ``helixlab.client`` talks to a running service (for notebooks).

Importing this package loads neither numpy nor OpenCV; only ``httpx`` when the client is used.
"""
