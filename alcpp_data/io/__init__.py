"""Readers and writers at the edges: NIfTI images, VerSe trees and centroids, Slicer markups."""
