"""graphfuse: what did each estimator believe about a ground rover, why did it change, and was it honest?"""
__version__ = "0.1.0"
