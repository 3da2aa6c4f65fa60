//! LeRobot datasets whose camera is an mp4 video, written by LeRobot 0.4.4
//! (v3.0) and by its `encode_video_frames` in the v2.1 layout
//! (`tools/make_video_fixtures.py`): every row's frame is the one LeRobot's
//! reader picks, compared with the frames PyAV decoded there.
mod common;

use std::path::{Path, PathBuf};

use common::{chain, copy_dir, fixtures};
use vadf_api::EpisodeBuffer;
use vadf_data::{read_lerobot, DataError, KeySpec, LerobotKeys, DEFAULT_MAX_BYTES};

const KEY: &str = "observation.images.top";

fn keys() -> LerobotKeys {
    LerobotKeys {
        state: vec![KeySpec::all("observation.state")],
        action: KeySpec::all("action"),
        image: Some(KEY.into()),
    }
}

fn read(root: &Path) -> Result<EpisodeBuffer, DataError> {
    read_lerobot(root, &keys(), DEFAULT_MAX_BYTES)
}

fn scratch(version: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join(version);
    copy_dir(&fixtures().join(version), &root);
    (dir, root)
}

fn video_error(root: &Path) -> String {
    let Err(e) = read(root) else {
        panic!("{}: read without an error", root.display())
    };
    let msg = chain(&e);
    assert!(matches!(e, DataError::Video { .. }), "{msg}");
    assert!(msg.contains(KEY), "names the key: {msg}");
    msg
}

#[cfg(feature = "video")]
mod decoded {
    use super::*;

    const VERSIONS: [&str; 2] = ["lerobot_video_v21", "lerobot_video_v30"];

    /// Sum of absolute differences of two frames.
    fn l1(a: &[u8], b: &[u8]) -> u64 {
        a.iter().zip(b).map(|(&x, &y)| x.abs_diff(y) as u64).sum()
    }

    #[test]
    fn every_row_gets_the_frame_lerobot_picks() {
        for v in VERSIONS {
            let root = fixtures().join(v);
            let b = read(&root).unwrap();
            assert_eq!(b.episode_ends, vec![6, 14], "{v}");
            // state = [t, episode], the frame index within its episode
            for t in 0..b.len() {
                let ep = usize::from(t >= 6);
                let step = if ep == 0 { t } else { t - 6 };
                assert_eq!(b.state_row(t), &[step as f32, ep as f32], "{v} row {t}");
            }
            let reference = std::fs::read(root.join("reference_frames.u8")).unwrap();
            let frames = b.frames.as_ref().unwrap();
            let px = 48 * 64 * 3;
            assert_eq!((frames.len(), reference.len()), (14, 14 * px), "{v}");
            let refs: Vec<&[u8]> = reference.chunks(px).collect();
            let mut worst = 0;
            for (t, f) in frames.iter().enumerate() {
                assert_eq!((f.width, f.height), (64, 48), "{v} row {t}");
                let diff = f.data.iter().zip(refs[t]).map(|(&a, &b)| a.abs_diff(b));
                worst = worst.max(diff.max().unwrap());
                // the frame is this row's: nearer its own reference than any other row's
                let own = l1(&f.data, refs[t]);
                for (u, r) in refs.iter().enumerate().filter(|(u, _)| *u != t) {
                    assert!(
                        own < l1(&f.data, r),
                        "{v}: row {t} is nearer row {u}'s frame"
                    );
                }
            }
            // AV1 decoding is exact; what differs is the YUV -> RGB conversion of
            // two libswscale versions (Debian's and PyAV's bundled one)
            assert!(
                worst <= 2,
                "{v}: frames differ from PyAV's by up to {worst}"
            );
        }
    }

    #[test]
    fn the_registry_builds_a_video_dataset() {
        let reg = vadf_api::Registry::with_builtins().unwrap();
        let ctx =
            vadf_api::testing::fixtures::context(&reg, vadf_api::testing::fixtures::dims(2, 2, 4))
                .with_file(fixtures().join("config.toml"))
                .with_key("dataset");
        let table: toml::Table =
            format!("kind = \"lerobot\"\npath = \"lerobot_video_v30\"\nimage_key = \"{KEY}\"")
                .parse()
                .unwrap();
        let ds = reg.build_dataset(&ctx, &table).unwrap();
        assert!(ds.describe().contains(KEY));
        assert_eq!(ds.load().unwrap().frames.unwrap().len(), 14);
        let bad: toml::Table = format!("{table}video_tolerance_s = 0\n").parse().unwrap();
        let msg = reg
            .validate(&ctx, vadf_api::PluginKind::Dataset, &bad)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("dataset.video_tolerance_s"), "{msg}");
    }

    #[test]
    fn a_timestamp_past_the_video_is_refused() {
        // episode 1 has 8 rows; give it episode 0's 6-frame video
        let (_d, root) = scratch("lerobot_video_v21");
        let dir = root.join(format!("videos/chunk-000/{KEY}"));
        std::fs::copy(
            dir.join("episode_000000.mp4"),
            dir.join("episode_000001.mp4"),
        )
        .unwrap();
        let msg = video_error(&root);
        assert!(
            msg.contains("episode_000001.mp4")
                && msg.contains("no frame at timestamp 0.600000 s")
                && msg.contains("past the video's last frame at 0.500000 s"),
            "{msg}"
        );
    }

    #[test]
    fn a_codec_without_decoder_is_named() {
        // the AV1 brand and sample entry renamed: ffmpeg knows no decoder for it
        let (_d, root) = scratch("lerobot_video_v30");
        let file = root.join(format!("videos/{KEY}/chunk-000/file-000.mp4"));
        let mut bytes = std::fs::read(&file).unwrap();
        while let Some(at) = bytes.windows(4).position(|w| w == b"av01") {
            bytes[at..at + 4].copy_from_slice(b"zzzz");
        }
        std::fs::write(&file, bytes).unwrap();
        let msg = video_error(&root);
        assert!(
            msg.contains("file-000.mp4") && msg.contains("no decoder"),
            "{msg}"
        );
    }

    #[test]
    fn a_corrupt_video_is_an_error() {
        let (_d, root) = scratch("lerobot_video_v30");
        let file = root.join(format!("videos/{KEY}/chunk-000/file-000.mp4"));
        std::fs::write(&file, b"not an mp4 at all").unwrap();
        let msg = video_error(&root);
        assert!(msg.contains("cannot open it as a video"), "{msg}");
    }

    #[test]
    fn a_video_of_another_size_is_refused() {
        let (_d, root) = scratch("lerobot_video_v30");
        let info = root.join("meta/info.json");
        let text = std::fs::read_to_string(&info).unwrap();
        let text = text.replacen("48,\n                64,", "48,\n                32,", 1);
        std::fs::write(&info, text).unwrap();
        let msg = video_error(&root);
        assert!(msg.contains("the video is 64x48"), "{msg}");
    }
}

#[cfg(not(feature = "video"))]
#[test]
fn without_the_feature_a_video_says_how_to_build() {
    let msg = video_error(&fixtures().join("lerobot_video_v30"));
    assert!(
        msg.contains("--features video") && msg.contains("libavcodec-dev"),
        "{msg}"
    );
}

#[test]
fn a_missing_video_names_file_and_key() {
    let (_d, root) = scratch("lerobot_video_v21");
    let file = root.join(format!("videos/chunk-000/{KEY}/episode_000001.mp4"));
    std::fs::remove_file(&file).unwrap();
    let msg = video_error(&root);
    assert!(
        msg.contains("episode_000001.mp4") && msg.contains("missing"),
        "{msg}"
    );
}

#[test]
fn a_camera_that_is_not_a_video_is_refused() {
    let k = LerobotKeys {
        image: Some("action".into()),
        ..keys()
    };
    let e = read_lerobot(&fixtures().join("lerobot_video_v30"), &k, DEFAULT_MAX_BYTES).unwrap_err();
    let msg = chain(&e);
    assert!(
        matches!(e, DataError::Dtype { .. }) && msg.contains("expected video"),
        "{msg}"
    );
    let k = LerobotKeys {
        image: Some("observation.images.side".into()),
        ..keys()
    };
    let e = read_lerobot(&fixtures().join("lerobot_video_v30"), &k, DEFAULT_MAX_BYTES).unwrap_err();
    assert!(matches!(e, DataError::MissingKey { .. }), "{}", chain(&e));
}
