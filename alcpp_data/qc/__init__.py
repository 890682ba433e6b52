"""Pictures people check by looking: samples with landmarks, label-check findings, cutting planes.

``draw`` holds the shared slicing and overlay helpers; each picture kind has its own module.
"""
