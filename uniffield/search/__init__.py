"""Language queries in 3D (LERF / GeFF relevancy with uncertainty weighting).

- :mod:`~uniffield.search.space`: embedding spaces: which text encoder answers a field's teacher;
- :mod:`~uniffield.search.relevancy`: relevancy against negatives, uncertainty weighting;
- :mod:`~uniffield.search.clusters`: top-k 3D clusters of high relevancy (Open3D DBSCAN);
- :mod:`~uniffield.search.query`: the query of a field at its surface and in rendered views
  (:meth:`uniffield.field.FeatureField.query_text`, ``uniffield query``).
"""
