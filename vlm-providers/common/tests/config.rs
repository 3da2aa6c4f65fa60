//! The shared config checks name the key that is wrong.
use vadf_api::{BuildContext, PolicyDims, Registry};
use vadf_vlm_common::config::{self, HttpKeys};
use vadf_vlm_common::{check_images, ImageOptions, RetryPolicy};

fn with_ctx(f: impl FnOnce(&BuildContext)) {
    let reg = Registry::with_builtins().unwrap();
    let ctx = BuildContext {
        registry: &reg,
        policy: PolicyDims {
            state_dim: 2,
            action_dim: 2,
            horizon: 16,
            n_obs_steps: 2,
            n_action_steps: 8,
            image_size: None,
            n_points: None,
            state_indices: None,
        },
        device: vadf_api::tch::Device::Cpu,
        file: "test.toml".into(),
        key: "oracle.vlm".into(),
        seed: 0,
    };
    f(&ctx)
}

fn keys(image: &ImageOptions) -> HttpKeys<'_> {
    HttpKeys {
        base_url: "http://127.0.0.1:8000/v1/",
        model: "m",
        timeout_s: 30.0,
        retry: RetryPolicy {
            max_retries: config::default_max_retries(),
            backoff_ms: config::default_backoff_ms(),
            max_backoff_ms: config::default_max_backoff_ms(),
        },
        max_images: Some(8),
        image,
    }
}

fn err(ctx: &BuildContext, k: HttpKeys) -> String {
    k.check(ctx, "the served model").unwrap_err().to_string()
}

#[test]
fn good_keys_pass_and_give_the_endpoint_url() {
    let image = ImageOptions::default();
    with_ctx(|ctx| {
        keys(&image).check(ctx, "the served model").unwrap();
        let e = keys(&image).endpoint("/chat/completions", None).unwrap();
        assert_eq!(e.url(), "http://127.0.0.1:8000/v1/chat/completions");
    });
}

#[test]
fn each_bad_key_is_named() {
    let image = ImageOptions::default();
    let small = ImageOptions {
        size: 8,
        ..ImageOptions::default()
    };
    with_ctx(|ctx| {
        let e = err(
            ctx,
            HttpKeys {
                base_url: "ftp://x",
                ..keys(&image)
            },
        );
        assert!(
            e.contains("oracle.vlm.base_url") && e.contains("http or https"),
            "{e}"
        );
        let e = err(
            ctx,
            HttpKeys {
                base_url: "not a url",
                ..keys(&image)
            },
        );
        assert!(
            e.contains("oracle.vlm.base_url") && e.contains("not a URL"),
            "{e}"
        );
        let e = err(
            ctx,
            HttpKeys {
                timeout_s: 0.0,
                ..keys(&image)
            },
        );
        assert!(e.contains("oracle.vlm.timeout_s"), "{e}");
        let mut k = keys(&image);
        k.retry.max_retries = 21;
        assert!(err(ctx, k).contains("oracle.vlm.max_retries"));
        let e = err(
            ctx,
            HttpKeys {
                max_images: Some(0),
                ..keys(&image)
            },
        );
        assert!(e.contains("oracle.vlm.max_images"), "{e}");
        let e = err(
            ctx,
            HttpKeys {
                image: &small,
                ..keys(&image)
            },
        );
        assert!(
            e.contains("oracle.vlm.image") && e.contains("image.size = 8"),
            "{e}"
        );
        let e = err(
            ctx,
            HttpKeys {
                model: " ",
                ..keys(&image)
            },
        );
        assert!(
            e.contains("oracle.vlm.model") && e.contains("must name the served model"),
            "{e}"
        );
    });
}

#[test]
fn check_images_uses_the_given_bound() {
    let image = ImageOptions::default();
    with_ctx(|ctx| {
        check_images(ctx, Some(64), 64, &image).unwrap();
        let e = check_images(ctx, Some(65), 64, &image)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("oracle.vlm.max_images") && e.contains("64"),
            "{e}"
        );
        check_images(ctx, None, 64, &image).unwrap();
    });
}
