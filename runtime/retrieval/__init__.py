"""Net-AF retrieval: fused descriptor distances, the search index, the query-dependent alpha."""
