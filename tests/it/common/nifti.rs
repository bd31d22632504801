//! A NIfTI-1 file writer for tests (tests/it/io_nifti_dicom.rs, tests/fuzz_inputs.rs).

/// The NIfTI-1 header fields the tests vary; written little-endian at their standard offsets.
#[derive(Clone)]
pub struct Nii {
    pub dim: [i16; 8],
    pub datatype: i16,
    pub bitpix: i16,
    pub pixdim: [f32; 8],
    pub scl_slope: f32,
    pub scl_inter: f32,
    pub xyzt_units: u8,
    pub qform_code: i16,
    pub sform_code: i16,
    pub quatern: [f32; 3],
    pub qoffset: [f32; 3],
    pub srow: [[f32; 4]; 3],
}

impl Nii {
    pub fn new(dims: [usize; 3], datatype: i16, bitpix: i16) -> Nii {
        Nii {
            dim: [
                3,
                dims[0] as i16,
                dims[1] as i16,
                dims[2] as i16,
                1,
                1,
                1,
                1,
            ],
            datatype,
            bitpix,
            pixdim: [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
            scl_slope: 0.0,
            scl_inter: 0.0,
            xyzt_units: 2,
            qform_code: 0,
            sform_code: 0,
            quatern: [0.0; 3],
            qoffset: [0.0; 3],
            srow: [[0.0; 4]; 3],
        }
    }

    /// Header, an empty extension block, then `data`.
    pub fn bytes(&self, data: &[u8]) -> Vec<u8> {
        let mut h = vec![0u8; 348];
        let put = |h: &mut Vec<u8>, at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
        put(&mut h, 0, &348i32.to_le_bytes());
        for (k, d) in self.dim.iter().enumerate() {
            put(&mut h, 40 + 2 * k, &d.to_le_bytes());
        }
        put(&mut h, 70, &self.datatype.to_le_bytes());
        put(&mut h, 72, &self.bitpix.to_le_bytes());
        for (k, p) in self.pixdim.iter().enumerate() {
            put(&mut h, 76 + 4 * k, &p.to_le_bytes());
        }
        put(&mut h, 108, &352f32.to_le_bytes());
        put(&mut h, 112, &self.scl_slope.to_le_bytes());
        put(&mut h, 116, &self.scl_inter.to_le_bytes());
        h[123] = self.xyzt_units;
        put(&mut h, 252, &self.qform_code.to_le_bytes());
        put(&mut h, 254, &self.sform_code.to_le_bytes());
        for (k, q) in self.quatern.iter().chain(&self.qoffset).enumerate() {
            put(&mut h, 256 + 4 * k, &q.to_le_bytes());
        }
        for (r, row) in self.srow.iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                put(&mut h, 280 + 16 * r + 4 * c, &v.to_le_bytes());
            }
        }
        put(&mut h, 344, b"n+1\0");
        h.extend_from_slice(&[0, 0, 0, 0]);
        h.extend_from_slice(data);
        h
    }
}
