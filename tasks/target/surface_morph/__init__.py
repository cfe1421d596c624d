"""Surface morph (§8, §8.1, §9.1): curve Poisson on the template skin, two-way snap, inversion repair, ear boxes, partial scans."""
