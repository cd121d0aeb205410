//! The ring of image pixels just outside a part's footprint: what the camera saw around a
//! posture's outline. The gate's continuation feature and the matcher's support test both look
//! there.

/// How far a pixel is from a footprint pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reach {
    /// Euclidean: discs about each footprint pixel.
    Disc,
    /// Chessboard: squares about each footprint pixel.
    Square,
}

/// The pixels (u, v) inside the image (`width` × `height`) that lie within `outer_px` of some
/// footprint pixel of `px` and farther than `inner_px` from every one (`reach` says how the
/// distance is measured). Empty when the ring's bounding box would exceed 4 M pixels (a part
/// filling the image has no ring to look at).
pub fn ring_pixels(
    px: &[(i64, i64)],
    inner_px: i64,
    outer_px: i64,
    reach: Reach,
    width: usize,
    height: usize,
) -> Vec<(usize, usize)> {
    let (Some(umin), Some(umax), Some(vmin), Some(vmax)) = (
        px.iter().map(|p| p.0).min(),
        px.iter().map(|p| p.0).max(),
        px.iter().map(|p| p.1).min(),
        px.iter().map(|p| p.1).max(),
    ) else {
        return Vec::new();
    };
    let (u0, v0) = (umin - outer_px, vmin - outer_px);
    let (bw, bh) = (
        (umax + outer_px - u0 + 1) as usize,
        (vmax + outer_px - v0 + 1) as usize,
    );
    if bw.saturating_mul(bh) > 4_000_000 {
        return Vec::new();
    }
    // 0 = outside, 1 = ring, 2 = footprint (and the band next to it).
    let mut mask = vec![0u8; bw * bh];
    let mut splat = |r: i64, val: u8| {
        for &(u, v) in px {
            for dv in -r..=r {
                for du in -r..=r {
                    if reach == Reach::Disc && du * du + dv * dv > r * r {
                        continue;
                    }
                    let (x, y) = ((u + du - u0) as usize, (v + dv - v0) as usize);
                    let m = &mut mask[y * bw + x];
                    *m = (*m).max(val);
                }
            }
        }
    };
    splat(outer_px, 1);
    splat(inner_px, 2);
    let mut out = Vec::new();
    for y in 0..bh {
        for x in 0..bw {
            if mask[y * bw + x] != 1 {
                continue;
            }
            let (u, v) = (x as i64 + u0, y as i64 + v0);
            if u >= 0 && v >= 0 && (u as usize) < width && (v as usize) < height {
                out.push((u as usize, v as usize));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ring_lies_between_the_two_radii_and_inside_the_image() {
        let ring = ring_pixels(&[(10, 10)], 2, 4, Reach::Disc, 100, 100);
        assert!(!ring.is_empty());
        for (u, v) in &ring {
            let d2 = (*u as i64 - 10).pow(2) + (*v as i64 - 10).pow(2);
            assert!(d2 > 4 && d2 <= 16, "({u}, {v})");
        }
        // (14, 10) is at 4, (12, 10) at 2: one in, one out.
        assert!(ring.contains(&(14, 10)) && !ring.contains(&(12, 10)));
        // At the image's corner only the part inside the image is returned.
        let corner = ring_pixels(&[(0, 0)], 1, 3, Reach::Disc, 100, 100);
        assert!(corner.iter().all(|&(u, v)| u <= 3 && v <= 3));
        assert!(ring_pixels(&[], 1, 3, Reach::Disc, 100, 100).is_empty());
        // Squares: the corner (14, 14) is 4 away on the chessboard, outside the disc.
        let square = ring_pixels(&[(10, 10)], 2, 4, Reach::Square, 100, 100);
        assert!(square.contains(&(14, 14)) && !ring.contains(&(14, 14)));
        assert!(!square.contains(&(12, 12)) && square.len() == 9 * 9 - 5 * 5);
    }
}
