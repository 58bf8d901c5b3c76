"""The candidate-selection stage (config key ``candidates``): the global index (``selector``) and the pipeline's
stage around it (``stage``)."""
