//! Inputs against the fuzz targets (`fuzz/`), kept as regression tests that plain
//! `cargo test` runs: each must give an answer (frames or an error), never panic, abort or
//! allocate without bound.

use std::path::Path;

use rivulet_cconv::data::decode_dlf;

/// One zstd frame (no content size, 128 KiB window) of `blocks` RLE blocks, each 4 bytes that
/// decompress to 128 KiB of `0x90` (an empty msgpack list).
fn zstd_rle_bomb(blocks: usize) -> Vec<u8> {
    let mut z = vec![0x28, 0xb5, 0x2f, 0xfd, 0x00, 0x38];
    for i in 0..blocks {
        // Block header, little endian: size 0x20000 << 3 | RLE (1) << 1 | last block.
        let last = (i + 1 == blocks) as u8;
        z.extend_from_slice(&[0x02 | last, 0x00, 0x10, 0x90]);
    }
    z
}

#[test]
fn a_dlf_file_of_zstd_rle_blocks_is_refused_not_decompressed_to_2_gib() {
    // 64 KB of RLE blocks claim 2 GiB of output: the reader decompressed all of it (the
    // fuzzer's 2 GiB RSS limit stopped it), and would have on any machine.
    let bomb = zstd_rle_bomb(16_000);
    assert!(bomb.len() < 65_536);
    let e = decode_dlf(&bomb, Path::new("bomb.msgpack.zst"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("bomb.msgpack.zst"), "{e}");
    assert!(e.contains("decompresses to more than"), "{e}");
}

#[test]
fn a_small_zstd_frame_still_decompresses_and_reaches_the_msgpack_reader() {
    // Two blocks (256 KiB of empty lists) are within the limit: the error is about the
    // content, so the limit only refuses bombs.
    let e = decode_dlf(&zstd_rle_bomb(2), Path::new("small.msgpack.zst"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("small.msgpack.zst: no frames"), "{e}");
}
