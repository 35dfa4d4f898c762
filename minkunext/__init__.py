"""minkunext: MinkUNeXt LiDAR place recognition in plain PyTorch."""
__version__ = "0.1.0"


def embed_clouds(*args, **kwargs):
    """See :func:`minkunext.embedding.embed_clouds`."""
    from .embedding import embed_clouds as _embed
    return _embed(*args, **kwargs)
