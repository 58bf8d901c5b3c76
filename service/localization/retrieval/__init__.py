"""The retrieval stage (pipeline config key ``candidates``): the K candidate references of each query frame.

``config`` (:class:`RetrievalConfig`), ``vocabulary`` (the global descriptor), ``index`` (a reference set stacked
for search), ``retriever`` (one reference set's ranking: :class:`Retriever`) and ``stage`` (the pipeline's stage
around them: :class:`RetrievalStage`).
"""
