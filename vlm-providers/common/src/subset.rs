//! Choosing which of many frames to send: a uniform subset that keeps the
//! first and the last.
use vadf_api::ContentPart;

/// Keeps at most `max` of `n` items, spread uniformly and always including
/// the first and the last (only the last when `max` is 1); returns the kept
/// indices in order.
pub fn uniform_subset(n: usize, max: usize) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    if max == 0 {
        return Vec::new();
    }
    if max == 1 {
        return vec![n - 1];
    }
    (0..max)
        .map(|i| (i as f64 * (n - 1) as f64 / (max - 1) as f64).round() as usize)
        .collect()
}

/// Drops images beyond `max` uniformly ([`uniform_subset`]), keeping every
/// text part in place, and logs a warning naming the images kept.
pub fn thin_images<'a>(
    parts: &'a [ContentPart],
    max: Option<usize>,
    who: &str,
) -> Vec<&'a ContentPart> {
    let n_img = parts
        .iter()
        .filter(|p| matches!(p, ContentPart::Image(_)))
        .count();
    let Some(max) = max.filter(|&m| n_img > m) else {
        return parts.iter().collect();
    };
    let keep = uniform_subset(n_img, max);
    tracing::warn!(
        target: "vadf::vlm",
        "{who}: request has {n_img} images but max_images = {max}; sending images {keep:?} (oldest first)"
    );
    let mut i = 0;
    parts
        .iter()
        .filter(|p| match p {
            ContentPart::Image(_) => {
                let k = keep.contains(&i);
                i += 1;
                k
            }
            ContentPart::Text(_) => true,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use vadf_api::RgbFrame;

    use super::*;

    #[test]
    fn uniform_subset_keeps_ends() {
        assert_eq!(uniform_subset(3, 8), vec![0, 1, 2]);
        assert_eq!(uniform_subset(10, 3), vec![0, 5, 9]);
        assert_eq!(uniform_subset(10, 1), vec![9]);
        assert_eq!(uniform_subset(10, 0), Vec::<usize>::new());
        assert_eq!(uniform_subset(0, 4), Vec::<usize>::new());
        let s = uniform_subset(100, 8);
        assert_eq!((s.len(), s[0], s[7]), (8, 0, 99));
        assert!(s.windows(2).all(|w| w[0] < w[1]), "{s:?}");
    }

    fn image(v: u8) -> ContentPart {
        ContentPart::Image(RgbFrame::new(1, 1, vec![v; 3]).unwrap())
    }

    #[test]
    fn thin_images_keeps_text_and_the_chosen_images_in_order() {
        let mut parts: Vec<ContentPart> = (0..5).map(image).collect();
        parts.insert(2, ContentPart::Text("mid".into()));
        parts.push(ContentPart::Text("end".into()));
        let kept = thin_images(&parts, Some(3), "test");
        let shown: Vec<String> = kept
            .iter()
            .map(|p| match p {
                ContentPart::Image(f) => f.data[0].to_string(),
                ContentPart::Text(t) => t.clone(),
            })
            .collect();
        assert_eq!(shown, ["0", "mid", "2", "4", "end"]);
        assert_eq!(thin_images(&parts, None, "test").len(), parts.len());
        assert_eq!(thin_images(&parts, Some(5), "test").len(), parts.len());
    }
}
