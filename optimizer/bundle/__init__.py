"""The optimiser's side of the avatar bundle: texture baking, rendering a bundle's views
(torch), and writing bundles. Reading them, and the format itself, is the shared layer's
``diffhead_formats.bundle``."""
