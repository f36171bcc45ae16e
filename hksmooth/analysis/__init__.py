"""Analyses on an eigenbasis or a domain.

* :mod:`~hksmooth.analysis.regression`: heat-kernel regression, degree selection;
* :mod:`~hksmooth.analysis.variance`: variance of smoothed noise, effective
  smoothness, variance filtrations;
* :mod:`~hksmooth.analysis.inference`: group tests, permutation inference, FDR;
* :mod:`~hksmooth.analysis.components`: connected pieces from the heat kernel;
* :mod:`~hksmooth.analysis.signature`: heat kernel signatures, bags of features;
* :mod:`~hksmooth.analysis.geodesic`: geodesic distance by the heat method;
* :mod:`~hksmooth.analysis.embedding`: heat-kernel embedding, clusters and
  distance, Varadhan's distance;
* :mod:`~hksmooth.analysis.retrieval`: bags of features of shape collections,
  k-nearest-neighbour classification, precision-recall curves, adjusted Rand index.
"""
