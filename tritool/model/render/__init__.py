"""Volume rendering of triplanes (SPEC §4): rays, samplers, decoder, compositing, the Renderer."""

from tritool.model.render.decoder import BackgroundMLP, TriplaneDecoder
from tritool.model.render.marcher import Composite, composite
from tritool.model.render.rays import camera_rays, gather_pixels, image_pixels, sample_patches, sample_random_pixels
from tritool.model.render.renderer import RenderConfig, Renderer, render_image
from tritool.model.render.sampler import RaySamples, ray_box_intersection, sample_importance, sample_uniform_grid

__all__ = [
    "BackgroundMLP",
    "Composite",
    "RaySamples",
    "RenderConfig",
    "Renderer",
    "TriplaneDecoder",
    "camera_rays",
    "composite",
    "gather_pixels",
    "image_pixels",
    "ray_box_intersection",
    "render_image",
    "sample_importance",
    "sample_patches",
    "sample_random_pixels",
    "sample_uniform_grid",
]
